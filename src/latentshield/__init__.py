"""latentshield: latent-space safety filters for image-based robot policies."""

__version__ = "0.1.0"

__all__ = ["__version__"]
