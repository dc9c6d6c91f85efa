"""A stand-alone foreground + instance-boundary segmentation U-Net (trained on its own, fast on a CPU).

Inference lives in ``model`` (this package imports nothing of training); ``train`` trains, exports
and evaluates it.
"""
from defcorn_agent.segmentation.model import (SHIPPED_WEIGHTS, SegmentationConfig, SegmentationInputError,
                                              SegmentationWeightsError, boundary_target, foreground_probability,
                                              init_params, load_segmenter, segment)

__all__ = [
    "SHIPPED_WEIGHTS",
    "SegmentationConfig",
    "SegmentationInputError",
    "SegmentationWeightsError",
    "boundary_target",
    "foreground_probability",
    "init_params",
    "load_segmenter",
    "segment",
]
