"""Training and export of the GroupNorm U-Net (``usseg-train``, ``usseg-export``)."""
