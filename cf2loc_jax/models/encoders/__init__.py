"""Stage-1 condition encoders and their building blocks (PyTorch semantics, channels-last).

- :mod:`.layers`: exact-erf GELU, LayerNorm/GroupNorm/BatchNorm2d, Linear/Conv2d with PyTorch
  init, ``nn.MultiheadAttention`` and the pre-norm ``nn.TransformerEncoderLayer``.
- :mod:`.interpolate`: ``F.interpolate`` (bicubic/bilinear, no antialias) as static matrices.
- :mod:`.vit`: the DINOv2 ViT-S/14 of Depth Anything V2.
- :mod:`.cnn`: a small trainable CNN backbone for CPU-sized configs.
- :mod:`.image_encoder`: photo -> image tokens + global descriptor.
- :mod:`.map_encoder`: floorplan (+ image tokens) -> map tokens; coordinate conventions.
"""
