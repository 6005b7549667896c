"""Training, evaluation and ONNX export of the ResNet18 focus estimator."""
