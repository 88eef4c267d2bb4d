"""pointocc_export: the PointOcc model as three ONNX graphs (projector, backbone, head)."""
