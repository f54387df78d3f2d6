"""gimdiff: text-to-3D through multi-chart geometry images (GIMDiffusion).

Importing this package is cheap: it imports neither torch nor onnxruntime, nor trimesh or scipy.
The Python API (`gimdiff_cli.api`, docs/api.md) is re-exported here and loads on first use:

    import gimdiff_cli

    model = gimdiff_cli.open_model()
    model.generate("a red mug").save("mug.glb")

The numeric layers (`gim`, `mesh`) depend on numpy alone; the command line lives in `gimdiff_cli.cli`.
"""

__version__ = "0.1.0"

# Names of gimdiff_cli.api, loaded when first asked for (PEP 562), so `import gimdiff_cli` stays
# free of numpy too. (`convert` is the subpackage; the API's function is `convert_mesh`.)
_API = ("GeometryImage", "MeshOptions", "Model", "NoSurface", "Prompt", "Sample", "convert_mesh", "export",
        "extract", "load_gim", "mesh_options", "open_model", "save_gim", "save_preview")

__all__ = ["__version__", *_API]


def __getattr__(name: str):
    if name in _API:
        from importlib import import_module

        return getattr(import_module("gimdiff_cli.api"), name)
    raise AttributeError(f"module 'gimdiff_cli' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_API})
