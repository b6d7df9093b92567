"""ONNX exporter for MotionReFit: text encoder, denoiser, coordinator, manifest and parity checks.

Run ``python -m exporter --help``. Needs the development environment (torch, onnx, transformers).
"""
