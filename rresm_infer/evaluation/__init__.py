"""Evaluation layer: scoring the model against ground truth (``rresm-eval``), its metrics, and the StereoSGBM
baseline it is compared with.

It may import the runtime (``rresm_infer``'s top-level modules) and numpy/OpenCV/click/tqdm; never
``rresm_infer.tools``, the training package ``export`` or ``onnx``, so that it runs from the runtime install alone.
"""
