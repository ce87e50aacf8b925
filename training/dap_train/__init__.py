"""DAP: discrete-token autoregressive planner, by stage. `config` is the one configuration of every
stage; `model` the networks and the PyTorch reference decoder; `data` the scenes (simulator
episodes, procedural scenes, raster, shard format); `train` Stage I (bc) and Stage II (sac_bc) and
the whole run (pipeline); `export` the ONNX graphs and manifest, the test fixtures and the model
card; `eval.open_loop` metrics on logged scenes; `eval.closed_loop` the simulator harness."""
