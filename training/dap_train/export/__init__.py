"""What leaves training: the ONNX graphs and manifest.json (onnx), the committed test fixtures
(fixtures) and a pipeline-trained model's MODEL_CARD.md (model_card)."""
