"""Scenes: highway-env episodes (scenarios, episode), the route command, the scene shard format
(scene_format) and the generator CLI (generate); the BEV raster (raster), procedural scenes
(synthetic) and fixture scenes read back for a client (client_scene). See docs/DATA.md and
docs/SCENE_FORMAT.md."""
