"""Colour constants and curves shared by every layer (numpy only, no torch import: the ONNX
player uses them too).

Images and lights are linear RGB with Rec. 709 / sRGB primaries (DESIGN.md); luminance is
`LUMINANCE · rgb`.
"""

import numpy as np

LUMINANCE = (0.2126, 0.7152, 0.0722)  # Rec. 709 / sRGB primaries, as the maps


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """The sRGB decoding curve (IEC 61966-2-1) for values in [0, 1]."""
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """The sRGB encoding curve; the input is clipped to [0, 1] first."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)
