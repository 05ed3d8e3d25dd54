"""gril_train: GRIL, BC, AGIL and BC+CGL training, ONNX export and int8 quantization for gril-pilot."""

__version__ = "0.1.0"
