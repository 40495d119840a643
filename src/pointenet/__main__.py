"""``python -m pointenet``: the command line (also ``torchrun -m pointenet train ...``)."""
import sys

from .cli.main import main

sys.exit(main())
