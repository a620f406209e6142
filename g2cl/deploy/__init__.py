"""On board: the ONNX export, the engines that run an encoder (torch or onnxruntime), and the
fix and track files for the tools an operator uses."""
