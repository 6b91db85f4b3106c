"""wavetex: streaming wavelet-compressed textures (the package's public surface)."""

__version__ = "0.1.0"
