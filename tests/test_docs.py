"""The documentation site: `mkdocs build --strict` passes (a warning, a broken link or anchor, a
docstring griffe cannot parse fails it), and the pages generated from the code hold what the code
has, and the equations are rendered at build time (MathML, no script). Skipped when the docs extra
(mkdocs, mkdocs-material, mkdocstrings[python], latex2mathml) is not installed."""

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path
from xml.etree import ElementTree

import pytest

ROOT = Path(__file__).resolve().parents[1]
MISSING = [m for m in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python", "latex2mathml")
           if importlib.util.find_spec(m.split(".")[0]) is None
           or (m.count(".") and importlib.util.find_spec(m) is None)]
pytestmark = pytest.mark.skipif(bool(MISSING), reason=f"docs extra not installed ({', '.join(MISSING)})")


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site")
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1", OMP_NUM_THREADS="1")
    res = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file",
                          str(ROOT / "mkdocs.yml"), "--site-dir", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=600, env=env)
    assert res.returncode == 0, f"mkdocs build --strict failed:\n{res.stdout}\n{res.stderr}"
    return out


def _hooks():
    sys.path.insert(0, str(ROOT / "docs"))
    try:
        import hooks
    finally:
        sys.path.remove(str(ROOT / "docs"))
    return hooks


def page(site: Path, name: str) -> str:
    return (site / name / "index.html").read_text(encoding="utf-8")


def _commands(parser, words):
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield words + [name]
                yield from _commands(sub, words + [name])


def test_cli_reference_lists_every_command_and_option(site):
    from pointenet.cli.main import build_parser

    html = page(site, "cli")
    commands = list(_commands(build_parser(), ["pointenet"]))
    assert ["pointenet", "detect"] in commands
    for words in commands:  # nested ones too, e.g. pointenet detect eval
        assert f'id="{"-".join(words)}"' in html, " ".join(words)
    for option in ("--checkpoint", "--preset", "--no-progress", "--save-labels", "--format", "--voting"):
        assert option in html


def test_presets_page_lists_every_preset_with_its_parameter_count(site):
    from pointenet.models import list_presets

    html = page(site, "configuration")
    for name in list_presets():
        assert f"<code>{name}</code>" in html
    for count in ("1,162,456", "4,702,931", "8,685,232"):  # the authors' release, built by the hook
        assert count in html


def test_tutorials_embed_the_example_scripts(site):
    html = page(site, "tutorials")
    for script in sorted((ROOT / "examples").glob("*.py")):
        assert script.name in html
        first_def = next(line for line in script.read_text().splitlines() if line.startswith("def "))
        assert first_def.split("(")[0].replace("def ", "") in html, script.name


def test_api_reference_renders_the_docstrings(site):
    html = page(site, "api/ops")
    for name in ("fps.farthest_point_sample", "knn.knn", "gather.gather", "geometry.normal_curvature",
                 "geometry.sym3_eigh", "pose.pose", "interpolate.three_nn_interpolate"):
        assert f'id="pointenet.ops.{name}"' in html, name
    assert 'id="pointenet.nn.mge.MGE"' in page(site, "api/nn")
    assert "Multivariate Adaptive Aggregation" in page(site, "api/nn")


def test_generated_markdown_helpers():
    hooks = _hooks()
    assert hooks._cell("a | b <c> `x|y`") == "a \\| b &lt;c&gt; `x|y`"
    md = hooks.rst_to_markdown("Layout::\n\n    ROOT/a.txt\n    ROOT/b.txt\n\nSee :class:`Foo`.\n\n"
                               "===  ===\nkey  val\n===  ===\n``a``  1\n===  ===\n")
    assert "Layout:\n\n```text\nROOT/a.txt\nROOT/b.txt\n```" in md
    assert "See `Foo`." in md
    assert "| key | val |" in md and "| ``a`` | 1 |" in md
    assert "not part of this build" in hooks.module_summary("pointenet.no_such_module")


CODE = re.compile(r"<(pre|code)\b.*?</\1>", re.DOTALL)
RAW_LATEX = re.compile(r"\\[\[(]|\$\$")


def test_no_raw_latex_left_in_any_page(site):
    """Outside code, no page may show ``\\[``, ``\\(`` or ``$$``: a browser would print them."""
    for path in sorted(site.rglob("*.html")):
        text = CODE.sub("", path.read_text(encoding="utf-8"))
        raw = RAW_LATEX.search(text)
        assert raw is None, f"{path.relative_to(site)}: {text[max(0, raw.start() - 80): raw.end() + 80]!r}"
        assert not re.search(r"<script[^>]+src=\"(https?:)?//", text), f"{path}: a script from the network"


def test_concepts_equations_are_mathml(site):
    """Every display equation of the Concepts source becomes one ``<math display="block">``,
    with the symbols of its LaTeX (hand-picked: Phi, the calligraphic N, the sum, the odot)."""
    source = (ROOT / "docs" / "concepts.md").read_text(encoding="utf-8")
    html = page(site, "concepts")
    assert html.count('<math xmlns="http://www.w3.org/1998/Math/MathML" display="block">') == source.count("\\[")
    assert source.count("\\[") >= 8
    for symbol in ("&#x003A6;", "&#x1D4A9;", "&#x02211;", "&#x02299;"):
        assert symbol in html, symbol
    assert "mathjax" not in html.lower()
    for math in re.findall(r"<math\b.*?</math>", html, re.DOTALL):  # well-formed MathML Core
        tags = {el.tag.removeprefix(MATHML) for el in ElementTree.fromstring(math).iter()}
        assert tags <= MATHML_CORE, tags - MATHML_CORE


MATHML = "{http://www.w3.org/1998/Math/MathML}"
MATHML_CORE = {"math", "mrow", "mi", "mo", "mn", "mtext", "mspace", "msub", "msup", "msubsup", "mfrac",
               "munder", "mover", "munderover", "msqrt", "mroot", "mstyle", "mpadded", "mphantom",
               "mtable", "mtr", "mtd", "semantics", "annotation"}


def test_math_conversion_rejects_unknown_latex():
    hooks = _hooks()
    out = hooks.render_math('<p>a</p><div class="arithmatex">\\[\nx^{2} &lt; 1\n\\]</div>'
                            '<span class="arithmatex">\\(\\alpha_i\\)</span>')
    assert out.count("<math") == 2 and 'display="block"' in out and 'display="inline"' in out
    assert "<msup><mi>x</mi><mrow><mn>2</mn></mrow></msup><mo>&#x0003C;</mo>" in out
    assert "<msub><mi>&#x003B1;</mi><mi>i</mi></msub>" in out
    for bad in ("\\frac{1}{", "\\nosuchcommand x", "\\sin\\!x"):
        with pytest.raises(ValueError, match="cannot convert"):
            hooks.render_math(f'<span class="arithmatex">\\({bad}\\)</span>', "page.md")
