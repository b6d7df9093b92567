"""Training package (torch): data, MotionCutMix, denoiser, coordinator, training, evaluation."""
