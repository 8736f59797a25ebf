"""Rendering: SG triple-product shading (`shading`), the Monte Carlo reference (`reference`),
the procedural demo scene (`scene`) and the `render` command (`cli`)."""
