"""Segmenters for the closed loop (``eval.interfaces.Segmenter``): the oracle and an ONNX model.

The oracle reads the simulator's ground-truth masks (the paper's simulation
study); ``ModelSegmenter`` runs an exported model on the rendered B-mode image.
``eval.realism`` adds the oracle seen through a segmentation error model.
"""

from __future__ import annotations

import numpy as np

from usseg.inference import SegmentationModel, contour_of, select_blob

from .interfaces import RenderedFrame, SegmentedFrame


def union_of_vessels(frame: RenderedFrame) -> np.ndarray:
    """Every vessel's lumen (bool HxW): what a perfect vessel segmenter would see."""
    union = np.asarray(frame.mask).astype(bool)
    for m in frame.vessel_masks.values():
        union = union | (np.asarray(m) > 0)
    return union


def track(binary: np.ndarray, previous_centroid_uv: tuple[float, float] | None) -> SegmentedFrame:
    """The paper's blob rule: the blob closest to the previous vessel, and its contour."""
    mask, centroid, n = select_blob(binary, previous_centroid_uv)
    return SegmentedFrame(mask, contour_of(mask), centroid, n)


class OracleSegmenter:
    """Ground-truth masks as the segmentation.

    It segments *every* vessel (a perfect vessel segmenter does not know which
    one is the target) and picks the blob closest to the previous vessel, so the
    distractor scenario exercises target selection exactly like a model does.
    """

    def check_frame_size(self, shape_hw: tuple[int, int]) -> str:
        return ""

    def segment_frame(
        self, frame: RenderedFrame, previous_centroid_uv: tuple[float, float] | None, t_s: float = 0.0
    ) -> SegmentedFrame:
        return track(union_of_vessels(frame).astype(np.uint8), previous_centroid_uv)


class ModelSegmenter:
    """An exported ONNX model through ``usseg.inference.SegmentationModel``."""

    def __init__(self, path: str, threads: int = 1, spin: bool = False):
        self.model = SegmentationModel(path, threads=threads, spin=spin)

    def check_frame_size(self, shape_hw: tuple[int, int]) -> str:
        mh, mw = self.model.input_hw
        h, w = shape_hw
        if abs(mh / mw - h / w) > 0.01 * (h / w):
            return (
                f"model input {mh}x{mw} does not fit the {h}x{w} frames (aspect ratio differs); "
                f"export a model for {h}x{w} images"
            )
        return ""

    def segment_frame(
        self, frame: RenderedFrame, previous_centroid_uv: tuple[float, float] | None, t_s: float = 0.0
    ) -> SegmentedFrame:
        seg = self.model.segment(frame.image, previous_centroid_uv)
        return SegmentedFrame(seg.mask, seg.contour_uv, seg.centroid_uv, seg.n_blobs)
