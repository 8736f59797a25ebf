"""Colour constants shared by every layer (no torch import: the ONNX player uses them too).

Images and lights are linear RGB with Rec. 709 / sRGB primaries (DESIGN.md); luminance is
`LUMINANCE · rgb`.
"""

LUMINANCE = (0.2126, 0.7152, 0.0722)  # Rec. 709 / sRGB primaries, as the maps
