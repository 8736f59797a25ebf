"""Lighting: environment maps (`envmap`), SRBF fitting and peak detection (`fit`), HDR video
(`video`), and the `fit-light` command (`cli`)."""
