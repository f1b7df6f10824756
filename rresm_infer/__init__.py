"""rresm-infer: depth in millimetres from a stereo endoscope."""
