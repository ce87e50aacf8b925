"""DAP: discrete-token autoregressive planner. Training, ONNX export and reference decoding."""
