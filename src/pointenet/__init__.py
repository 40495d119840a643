"""PointeNet: a lightweight framework for point cloud analysis (Gu et al., CAGD 2024).

Multivariate Geometric Encoding (MGE) and Distance-aware Semantic Enhancement (DSE) in pure
PyTorch: runs on a CPU, and on CUDA when present, with no compilation step.
"""

__version__ = "0.1.0"
