"""gimdiff: text-to-3D through multi-chart geometry images (GIMDiffusion).

Importing this package is cheap: it imports neither torch nor onnxruntime. The numeric layers
(`gim`, `mesh`) depend on numpy alone; the command line lives in `gimdiff_cli.cli`.
"""

__version__ = "0.1.0"
