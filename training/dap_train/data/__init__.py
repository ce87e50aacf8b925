"""Simulator data: highway-env episodes (scenarios, episode), the route command, the scene
shard format (scene_format) and the generator CLI (generate). See docs/DATA.md and
docs/SCENE_FORMAT.md."""
