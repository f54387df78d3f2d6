"""torch layer: the collaborative model pair and the geometry VAE.

Names are imported from their submodules on first use (PEP 562), so importing one submodule of
this package (a bundle reader, say) does not pull in diffusers.
"""

from gimdiff_cli.lazy import lazy_exports

_EXPORTS = {
    "CollaborativeUNet": "gimdiff_cli.models.pair",
    "CommunicationLayer": "gimdiff_cli.models.pair",
    "attach_ip_adapter": "gimdiff_cli.models.pair",
    "make_geometry_vae": "gimdiff_cli.models.geometry_vae",
    "vae_scale_factor": "gimdiff_cli.models.geometry_vae",
    "geometry_vae_loss": "gimdiff_cli.models.geometry_vae",
    "GeometryVAELoss": "gimdiff_cli.models.geometry_vae",
}

__all__ = sorted(_EXPORTS)

__getattr__ = lazy_exports(__name__, _EXPORTS)
