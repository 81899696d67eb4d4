"""The embedded demo world: a procedurally generated small R2R in the MP3D/R2R file formats, and its renderer."""

from pipeline.demo.render import DemoRenderer
from pipeline.demo.world import WorldStats, generate_world

__all__ = ["DemoRenderer", "WorldStats", "generate_world"]
