"""Pictures: episode frames and videos (numpy rasteriser), training curves and the paper's episode figures."""
