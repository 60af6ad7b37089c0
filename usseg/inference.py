"""The one runtime wrapper for segmentation: an exported ONNX U-Net in onnxruntime.

Everything downstream (evaluation, the closed loop, annotation assistance) uses
:class:`SegmentationModel`, so the pre-processing is exactly the training one,
read from the metadata that ``usseg-export onnx`` embeds in the file:

1. the uint8 frame (any size) is resized to the network input (area averaging
   when shrinking, bilinear when enlarging: ``usseg.dataset.resize_pair``),
2. scaled by ``normalisation.scale`` then shifted by ``normalisation.offset``
   (1/255 and 0 by default: the [0, 1] images of ``SegmentationDataset``),
3. the logits go through a sigmoid, the probability map is resized back to the
   frame's size (bilinear) and thresholded (``metadata["threshold"]``).

When several blobs pass the threshold, the selected one is the blob closest to
the previous frame's vessel centroid (as the paper tracks the vessel); without
a previous centroid, the largest. ``all_blobs_mask`` keeps every blob.

"No vessel" (:class:`PresenceRule`): a blob counts as a vessel only if it is
large enough and the network is sure enough somewhere inside it; frames where
no blob passes report nothing (``found`` is False). The rule comes from the
model's metadata (``presence``) when the exporter wrote one, else
``PresenceRule()``'s defaults, and can be given explicitly.

Example::

    model = SegmentationModel("model.onnx", threads=2)
    seg = model.segment(frame)                       # first frame: largest blob
    seg = model.segment(next_frame, seg.centroid_uv) # then follow the vessel
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .cli_util import UsageError

METADATA_KEY = "usseg"
MODEL_FORMAT = "usseg-segmentation-onnx"
INPUT_NAME = "image"
OUTPUT_NAME = "logits"


class ModelFileError(UsageError):
    """An ONNX file that is missing, corrupt or not a usseg segmentation model."""


@dataclass
class Segmentation:
    """Result for one frame, all in the input frame's pixel coordinates (u = column, v = row)."""

    mask: np.ndarray  # uint8 {0,1} HxW: only the selected blob
    all_blobs_mask: np.ndarray  # uint8 {0,1} HxW: every blob above threshold (presence rule not applied)
    contour_uv: np.ndarray  # (N, 2) float64 boundary pixels of the selected blob; (0, 2) if none
    centroid_uv: tuple[float, float] | None  # mean (u, v) of the selected blob; None if nothing found
    probability: np.ndarray  # float32 HxW in [0, 1]
    n_blobs: int = 0  # blobs that pass the presence rule

    @property
    def found(self) -> bool:
        return self.centroid_uv is not None


@dataclass(frozen=True)
class PresenceRule:
    """When a thresholded blob counts as a vessel. Why: a network fires on dark, vessel-like tissue
    in frames without a vessel, and once it has learnt "no vessel" (README, "Sim-to-real tools":
    dice + BCE with vessel-free views) what is left is often small or uncertain where a lumen is
    neither. ``min_area_fraction`` is of the frame area (resolution-free); ``min_peak_probability`` is
    the highest probability inside the blob. ``PresenceRule(0, 0)`` (the default) keeps every blob: a
    rule is calibrated per model (``benchmarks/presence_calibration.py``)."""

    min_area_fraction: float = 0.0
    min_peak_probability: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.min_area_fraction < 1.0 and 0.0 <= self.min_peak_probability < 1.0):
            raise UsageError(
                f"presence rule area {self.min_area_fraction}, peak {self.min_peak_probability}: "
                "both must be within [0, 1)"
            )

    @classmethod
    def parse(cls, text: str) -> PresenceRule:
        """'AREA,PEAK' (e.g. '0.004,0.9') or 'off' (keep every blob)."""
        if text.strip().lower() == "off":
            return cls(0.0, 0.0)
        try:
            area, peak = (float(v) for v in text.split(","))
        except ValueError:
            raise UsageError(f"presence rule {text!r}: expected AREA,PEAK (e.g. 0.004,0.9) or off") from None
        return cls(area, peak)

    def keep(self, binary: np.ndarray, probability: np.ndarray) -> np.ndarray:
        """``binary`` with only the blobs that pass (8-connected)."""
        if self.min_area_fraction <= 0.0 and self.min_peak_probability <= 0.0:
            return binary
        n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
        if n <= 1:
            return binary
        from scipy import ndimage

        peak = np.asarray(ndimage.maximum(probability, labels, index=np.arange(1, n)))
        area = stats[1:, cv2.CC_STAT_AREA] / float(binary.size)
        ok = np.concatenate([[False], (area >= self.min_area_fraction) & (peak >= self.min_peak_probability)])
        return ok[np.asarray(labels, dtype=np.intp)].astype(np.uint8)


def select_blob(
    binary: np.ndarray,
    previous_centroid_uv: tuple[float, float] | None = None,
    min_area_px: int = 0,
    min_area_ratio: float = 0.0,
) -> tuple[np.ndarray, tuple[float, float] | None, int]:
    """(selected-blob mask, its centroid (u, v) or None, number of blobs).

    8-connected components of ``binary``; blobs smaller than ``min_area_px`` are
    ignored. The blob whose centroid is closest to ``previous_centroid_uv`` wins
    (the paper's rule), among the blobs at least ``min_area_ratio`` times as
    large as the largest (0: all; for sparse frames of a recording, where the
    previous vessel may be far and a small false blob near it); with no
    previous centroid, the largest.
    """
    binary = (np.asarray(binary) > 0).astype(np.uint8)
    n, labels, stats, cents = cv2.connectedComponentsWithStats(binary, connectivity=8)
    ids = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= max(1, min_area_px)]
    if not ids:
        return np.zeros_like(binary), None, 0
    if previous_centroid_uv is not None:
        pu, pv = float(previous_centroid_uv[0]), float(previous_centroid_uv[1])
        a_max = max(stats[i, cv2.CC_STAT_AREA] for i in ids)
        cand = [i for i in ids if stats[i, cv2.CC_STAT_AREA] >= min_area_ratio * a_max]
        best = min(cand, key=lambda i: (cents[i][0] - pu) ** 2 + (cents[i][1] - pv) ** 2)
    else:
        best = max(ids, key=lambda i: stats[i, cv2.CC_STAT_AREA])
    mask = (labels == best).astype(np.uint8)
    return mask, (float(cents[best][0]), float(cents[best][1])), len(ids)


def contour_of(mask: np.ndarray) -> np.ndarray:
    """(N, 2) float boundary pixel coordinates (u, v) of the largest outer contour of ``mask``."""
    if not mask.any():
        return np.zeros((0, 2), dtype=np.float64)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    c = max(contours, key=len)
    return c.reshape(-1, 2).astype(np.float64)


def resize_image(image: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """Training resize (``usseg.dataset.resize_pair``): area when shrinking, else bilinear."""
    h, w = size_hw
    if image.shape[:2] == (h, w):
        return image
    shrink = image.shape[0] >= h and image.shape[1] >= w
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def read_metadata(path: str | os.PathLike) -> dict:
    """The usseg metadata dict embedded in an ONNX file (raises ModelFileError)."""
    import onnx

    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: no such model file")
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as e:  # protobuf raises several types for truncated files
        raise ModelFileError(
            f"{path}: not a readable ONNX file ({type(e).__name__}); re-export it with usseg-export onnx"
        ) from e
    props = {p.key: p.value for p in proto.metadata_props}
    if METADATA_KEY not in props:
        raise ModelFileError(f"{path}: ONNX file has no usseg metadata; export it with usseg-export onnx")
    try:
        meta = json.loads(props[METADATA_KEY])
    except json.JSONDecodeError as e:
        raise ModelFileError(f"{path}: usseg metadata is not valid JSON ({e})") from e
    if meta.get("format") != MODEL_FORMAT:
        raise ModelFileError(f"{path}: metadata format {meta.get('format')!r} is not {MODEL_FORMAT!r}")
    return meta


class SegmentationModel:
    """An exported usseg U-Net in onnxruntime, with the training pre-processing built in.

    ``threads`` sets onnxruntime's intra-op threads (CPU); ``device`` is "cpu",
    "cuda" (error if the CUDA execution provider is missing) or "auto" (CUDA
    when available). ``spin=False`` stops idle worker threads from spinning,
    which matters when the simulator and controller share the CPU.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        threads: int = 2,
        device: str = "auto",
        threshold: float | None = None,
        min_area_px: int = 0,
        spin: bool = False,
        presence: PresenceRule | None = None,
    ):
        import onnxruntime as ort

        self.path = Path(path)
        self.metadata = read_metadata(self.path)
        try:
            self.input_hw = (int(self.metadata["input_hw"][0]), int(self.metadata["input_hw"][1]))
            norm = self.metadata.get("normalisation", {})
            self.scale = float(norm.get("scale", 1.0 / 255.0))
            self.offset = float(norm.get("offset", 0.0))
            self.threshold = float(self.metadata.get("threshold", 0.5) if threshold is None else threshold)
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise ModelFileError(f"{self.path}: incomplete usseg metadata ({e!r}); re-export the model") from e
        if not 0.0 < self.threshold < 1.0:
            raise UsageError(f"threshold {self.threshold}: must be in (0, 1)")
        self.min_area_px = int(min_area_px)
        if presence is None:
            stored = self.metadata.get("presence")
            try:
                presence = PresenceRule(**stored) if isinstance(stored, dict) else PresenceRule()
            except TypeError as e:
                raise ModelFileError(f"{self.path}: unreadable presence rule in the metadata ({e})") from e
        self.presence = presence
        available = ort.get_available_providers()
        if device == "cuda" and "CUDAExecutionProvider" not in available:
            raise UsageError(
                "device 'cuda' requested but onnxruntime has no CUDAExecutionProvider; use device 'cpu' or 'auto'"
            )
        if device not in ("auto", "cpu", "cuda"):
            raise UsageError(f"device {device!r}: expected auto, cpu or cuda")
        providers = ["CPUExecutionProvider"]
        if device in ("auto", "cuda") and "CUDAExecutionProvider" in available:
            providers.insert(0, "CUDAExecutionProvider")
        so = ort.SessionOptions()
        so.intra_op_num_threads = max(1, int(threads))
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
        try:
            self.session = ort.InferenceSession(str(self.path), so, providers=providers)
        except Exception as e:
            raise ModelFileError(
                f"{self.path}: onnxruntime cannot load the model ({str(e).splitlines()[0][:200]})"
            ) from e
        self.providers = self.session.get_providers()
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if len(inputs) != 1 or len(outputs) != 1 or len(inputs[0].shape) != 4:
            raise ModelFileError(
                f"{self.path}: expected one (B, 1, H, W) input and one output; not a usseg segmentation model"
            )
        shape = inputs[0].shape
        if shape[1] != 1 or tuple(shape[2:]) != self.input_hw:
            raise ModelFileError(
                f"{self.path}: input shape {shape} does not match metadata input_hw {list(self.input_hw)}"
            )
        self._in, self._out = inputs[0].name, outputs[0].name
        self.dynamic_batch = not isinstance(shape[0], int)

    def __repr__(self) -> str:
        return (
            f"SegmentationModel({str(self.path)!r}, input_hw={self.input_hw}, preset={self.metadata.get('preset')!r})"
        )

    def preprocess(self, image: np.ndarray) -> np.ndarray:
        """uint8 HxW frame -> (1, H_net, W_net) float32 network input."""
        img = np.asarray(image)
        if img.ndim == 3 and img.shape[2] in (1, 3, 4):
            img = img[..., 0] if img.shape[2] == 1 else cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2GRAY)
        if img.ndim != 2:
            raise UsageError(f"segment: expected a 2-D grayscale frame, got shape {img.shape}")
        if img.dtype != np.uint8:
            raise UsageError(f"segment: expected a uint8 frame, got {img.dtype}")
        x = resize_image(img, self.input_hw).astype(np.float32) * self.scale + self.offset
        return x[None]

    def probabilities(self, images: list[np.ndarray]) -> list[np.ndarray]:
        """Sigmoid probability at network resolution, one (H_net, W_net) array per frame."""
        if not images:
            return []
        batch = np.stack([self.preprocess(im) for im in images])
        if self.dynamic_batch:
            logits = self.session.run([self._out], {self._in: batch})[0]
        else:
            logits = np.concatenate([self.session.run([self._out], {self._in: b[None]})[0] for b in batch])
        return [(1.0 / (1.0 + np.exp(-lg[0].astype(np.float32)))).astype(np.float32) for lg in logits]

    def _finish(
        self, prob_net: np.ndarray, shape_hw: tuple[int, int], previous_centroid_uv, min_area_ratio: float = 0.0
    ) -> Segmentation:
        h, w = shape_hw
        prob = prob_net if prob_net.shape == (h, w) else cv2.resize(prob_net, (w, h), interpolation=cv2.INTER_LINEAR)
        prob = np.clip(prob, 0.0, 1.0).astype(np.float32)
        all_blobs = (prob > self.threshold).astype(np.uint8)
        vessels = self.presence.keep(all_blobs, prob)
        mask, centroid, n = select_blob(vessels, previous_centroid_uv, self.min_area_px, min_area_ratio)
        return Segmentation(mask, all_blobs, contour_of(mask), centroid, prob, n)

    def segment(
        self, image: np.ndarray, previous_centroid_uv: tuple[float, float] | None = None, min_area_ratio: float = 0.0
    ) -> Segmentation:
        """Segment one uint8 frame of any size; results at the frame's size."""
        prob = self.probabilities([image])[0]
        return self._finish(prob, np.asarray(image).shape[:2], previous_centroid_uv, min_area_ratio)

    def segment_batch(self, images: list[np.ndarray], previous_centroids_uv: list | None = None) -> list[Segmentation]:
        """Segment several frames in one onnxruntime call (frames may differ in size)."""
        probs = self.probabilities(list(images))
        prev = previous_centroids_uv or [None] * len(probs)
        return [self._finish(p, np.asarray(im).shape[:2], c) for p, im, c in zip(probs, images, prev)]
