//! Classify change-region crops with an ONNX image classifier (MobileNetV2) on tract, and the map-update policy.
