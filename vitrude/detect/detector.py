"""The ViTruDe frame detector: keypoints -> windows -> descriptor -> SVM -> trunk instances.

``TrunkDetector`` holds the descriptor, keypoint and SVM settings and the trained SVM as plain
arrays. ``fit`` trains on patches; ``classify_windows`` labels every keypoint window of a frame;
``detect`` groups the trunk windows of a frame into trunk instances (``TrunkDetection``: the
column of the trunk axis, the base row when the floor is seen below it, a score).

A model file is data, not code: a ``.npz`` of arrays with a JSON header carrying the format
version, every setting, the class names and a fingerprint of the training set. Loading a file
of another version, a damaged file, or a model whose descriptor differs from the one asked for
fails with a message that says so.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from vitrude.config import require
from vitrude.cvarrays import f32, u8
from vitrude.detect.axis import (
    AxisSettings,
    ExtentSettings,
    TrunkAxis,
    band_votes,
    base_row,
    fit_axis,
    texture_extent,
)
from vitrude.detect.colour import excess_green
from vitrude.detect.descriptors import CodeMaps, DescriptorSettings, code_maps, patch_descriptors, window_descriptors
from vitrude.detect.keypoints import KeypointSettings, edge_mask, lattice_keypoints
from vitrude.detect.svm import SvmModel, SvmSettings, train_svm
from vitrude.errors import VitrudeError
from vitrude.records import Frame, TrunkDetection

MODEL_FORMAT = "vitrude-trunk-detector"
MODEL_VERSION = 1


class ModelError(VitrudeError):
    """A model file is missing, damaged, of another format version, or of other settings."""


@dataclass(frozen=True)
class GroupingSettings:
    """How trunk windows become trunk instances."""

    column_gap_px: int = 20  # windows whose centres are closer than this in u belong together
    refine_axis: bool = True  # re-centre each trunk by a fine horizontal scan and the edge-pair axis fit
    scan_step_px: int = 3  # the fine scan's step; it covers +- half a window width
    merge_px: float = 10.0  # instances closer than this after refinement are one trunk
    axis_search_px: int = 20  # the edge-pair axis fit looks this far either side of the scan's column
    require_axis: bool = True  # drop instances whose axis no two bands of edges agree on
    axis: AxisSettings = field(default_factory=AxisSettings)
    edge_blur_px: float = 1.0  # Gaussian sigma before the axis fit's gradient (bark spots make false pairs)
    half_lattice: bool = True  # also classify the lattice shifted by half a spacing (trunks between columns)
    extra_axis_support: int = 3  # > 0: a further axis in a group's windows on this many bands is a trunk too
    max_extra_axes: int = 2  # ... at most this many per group
    extra_min_edge: float = 55.0  # ... with side edges at least this strong in every band
    extra_search_px: int = 25  # ... searched this far either side of the group's lattice column
    extra_max_rise_px: float = 40.0  # ... whose lowest band is at most this far above the first axis's
    base_agree_px: float = 30.0  # the edges' base row is kept when within this of the windows' estimate
    extent_from_texture: bool = True  # widen each axis over a lit side (trunks lit from the camera's side)
    extent: ExtentSettings = field(default_factory=ExtentSettings)
    # a vine's stake beside its trunk (thin, dark, straight: its edge pair often the strongest):
    # an axis with one at least this many times as wide beside it, whose lowest band is level
    # with its own or at most stake_base_gap_px below (on the same ground: a narrow trunk of a
    # row behind stands higher) and which is on at least stake_support_fraction of its bands,
    # is a stake (docs/detection.md, session 21); 0: no test
    stake_width_ratio: float = 2.0
    stake_base_gap_px: float = 20.0
    stake_support_fraction: float = 0.5
    stake_extras: bool = True  # ... the further axes too (else only the first axis of a group)

    def __post_init__(self) -> None:
        require(self.column_gap_px >= 0 and self.merge_px >= 0, "column_gap_px and merge_px must be >= 0")
        require(
            self.scan_step_px >= 1 and self.axis_search_px >= 1,
            "scan_step_px and axis_search_px must be >= 1",
        )
        require(self.edge_blur_px >= 0, "edge_blur_px must be >= 0")
        require(
            self.extra_axis_support >= 0 and self.max_extra_axes >= 0 and self.extra_search_px >= 1,
            "extra_axis_support and max_extra_axes must be >= 0, extra_search_px >= 1",
        )
        require(
            self.stake_width_ratio == 0 or self.stake_width_ratio >= 1,
            "stake_width_ratio must be 0 (no stake test) or >= 1",
        )
        require(
            self.stake_base_gap_px >= 0 and self.stake_support_fraction >= 0,
            "stake_base_gap_px and stake_support_fraction must be >= 0",
        )


@dataclass(frozen=True)
class DetectorSettings:
    descriptor: DescriptorSettings = field(default_factory=DescriptorSettings)
    keypoints: KeypointSettings = field(default_factory=KeypointSettings)
    svm: SvmSettings = field(default_factory=SvmSettings)
    grouping: GroupingSettings = field(default_factory=GroupingSettings)


PAPER_KERNELS: tuple[SvmSettings, ...] = (
    SvmSettings("linear"),
    SvmSettings("rbf"),
    SvmSettings("poly", 0.0),
    SvmSettings("poly", 100.0),
)


def paper_configurations() -> list[DetectorSettings]:
    """The paper's 8 detector configurations per dataset, in its tables' order: by colour then
    plus colour, each with LINEAR, RBF, POLY_C_0, POLY_C_100."""
    return [
        DetectorSettings(descriptor=DescriptorSettings(name=name), svm=kernel)
        for name in ("by-colour", "plus-colour")
        for kernel in PAPER_KERNELS
    ]


@dataclass(frozen=True)
class _FrameImages:
    """One frame as the detector reads it, each image computed once: (H, W, 3) RGB, (H, W) grey
    and the (H, W) edge mask the keypoints are chosen on."""

    rgb: NDArray[np.uint8]
    gray: NDArray[np.uint8]
    edges: NDArray[np.bool_]

    @classmethod
    def of(cls, rgb: NDArray[np.uint8], keypoints: KeypointSettings) -> _FrameImages:
        gray = u8(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
        return cls(rgb, gray, edge_mask(gray, keypoints))


@dataclass(frozen=True)
class WindowResult:
    """All keypoint windows of one frame: (K, 2) top-left corners, class index, trunk score."""

    corners_rc: NDArray[np.int64]
    classes: NDArray[np.int64]
    trunk_score: NDArray[np.float64]


class TrunkDetector:
    """Train, run, save and load the ViTruDe detector."""

    def __init__(
        self, settings: DetectorSettings, classes: tuple[str, ...], model: SvmModel, training: dict | None = None
    ) -> None:
        if "trunk" not in classes:
            raise ModelError(f"a detector needs a 'trunk' class, got {classes}")
        self.settings = settings
        self.classes = tuple(classes)
        self.model = model
        self.training = training or {}
        self.trunk_index = self.classes.index("trunk")
        self._pairs = model.pairs

    # ---- training ----------------------------------------------------------------------------
    @classmethod
    def fit(
        cls,
        patches: NDArray[np.uint8],
        labels: NDArray[np.int64],
        classes: tuple[str, ...],
        margin_px: int,
        settings: DetectorSettings,
        training: dict | None = None,
    ) -> TrunkDetector:
        """Train on (N, 100 + 2m, 30 + 2m, 3) patches with labels indexing ``classes``."""
        features = patch_descriptors(patches, margin_px, settings.descriptor)
        model, _svc = train_svm(features, labels, len(classes), settings.svm)
        info = dict(training or {})
        info.update({"n_train": int(len(labels)), "n_support_vectors": model.n_support_vectors})
        return cls(settings, classes, model, info)

    # ---- inference ---------------------------------------------------------------------------
    def predict_features(self, features: NDArray, dtype=np.float32) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """Class index and trunk score per descriptor row. The score is the mean signed decision
        value of the pairs that involve the trunk class (positive: trunk wins)."""
        classes, dec = self.model.predict(features, dtype)
        t = self.trunk_index
        score = np.zeros(len(classes))
        n = 0
        for p, (i, j) in enumerate(self._pairs):
            if t == i:
                score += dec[:, p]
                n += 1
            elif t == j:
                score -= dec[:, p]
                n += 1
        return classes, score / max(n, 1)

    def classify_windows(self, rgb: NDArray[np.uint8]) -> WindowResult:
        """Every keypoint window of an RGB frame with its class and trunk score."""
        return self._classify(_FrameImages.of(rgb, self.settings.keypoints))[0]

    def _classify(
        self, frame: _FrameImages, col_offset_px: int = 0, maps: CodeMaps | None = None
    ) -> tuple[WindowResult, CodeMaps | None]:
        """The classified keypoint windows (of the lattice shifted by ``col_offset_px``) and the
        frame's code maps (None without keypoints; computed unless given)."""
        kp = self.settings.keypoints
        corners = lattice_keypoints(frame.gray, kp, col_offset_px, frame.edges)
        if len(corners) == 0:
            return WindowResult(corners, np.zeros(0, np.int64), np.zeros(0)), maps
        if maps is None:
            maps = code_maps(frame.rgb, self.settings.descriptor, frame.gray)
        features = window_descriptors(
            maps, corners, (kp.window_height_px, kp.window_width_px), self.settings.descriptor
        )
        classes, score = self.predict_features(features)
        return WindowResult(corners, classes, score), maps

    def detect(self, frame: Frame | NDArray[np.uint8], stamp_ns: int | None = None) -> list[TrunkDetection]:
        """Trunk instances in one frame, left to right."""
        rgb = frame.image if isinstance(frame, Frame) else frame
        stamp = frame.stamp_ns if isinstance(frame, Frame) else int(stamp_ns or 0)
        return self.detect_with_windows(rgb, stamp)[0]

    def detect_with_windows(
        self, rgb: NDArray[np.uint8], stamp_ns: int = 0
    ) -> tuple[list[TrunkDetection], WindowResult]:
        """Trunk instances and the classified keypoint windows they came from."""
        frame = _FrameImages.of(rgb, self.settings.keypoints)
        windows, maps = self._classify(frame)
        if maps is None:
            return [], windows
        scan = (
            (lambda groups: self._fine_scan(maps, rgb.shape[:2], groups))
            if self.settings.grouping.refine_axis
            else None
        )
        edges = axis_images(rgb, self.settings.grouping, frame.gray) if self.settings.grouping.refine_axis else None
        inputs = _FrameInputs(rgb, self.trunk_index, self.settings, stamp_ns, self.classes, scan, edges)
        merge_px = self.settings.grouping.merge_px
        found = _suppressed(_axis_instances(windows, inputs), merge_px)
        if self.settings.grouping.half_lattice:
            # a trunk between two lattice columns fills half of each window and is often missed:
            # the lattice shifted by half a spacing sees it whole
            shifted, _ = self._classify(frame, self.settings.keypoints.spacing_px // 2, maps)
            found = _suppressed(found + _suppressed(_axis_instances(shifted, inputs), merge_px), merge_px)
        # widened only now: a lit side reaching over a neighbour must not suppress it
        return _widened(found, edges, self.settings.grouping), windows

    def _fine_scan(
        self, maps, shape_hw: tuple[int, int], groups: list[NDArray[np.int64]]
    ) -> list[tuple[float, float] | None]:
        """For each group of trunk windows (their corners): slide the windows sideways over
        +- half a window width and take the shift where the mean trunk score peaks (with a
        parabolic sub-pixel step). Returns (u_px, score) per group, None where no shift scores
        as trunk (the group is dropped)."""
        kp = self.settings.keypoints
        h, w = shape_hw
        half = kp.window_width_px // 2
        shifts = np.arange(-half, half + 1, self.settings.grouping.scan_step_px)
        cand, owner = [], []
        lefts0 = [int(np.median(corners[:, 1])) for corners in groups]
        for gi, (corners, left0) in enumerate(zip(groups, lefts0, strict=True)):
            tops = np.unique(corners[:, 0]).tolist()
            for s in shifts.tolist():
                left = min(max(left0 + s, 0), w - kp.window_width_px)  # np.clip's, for one int
                for t in tops:
                    cand.append((t, left))
                    owner.append((gi, s))
        if not cand:
            return []
        feats = window_descriptors(
            maps, np.array(cand, np.int64), (kp.window_height_px, kp.window_width_px), self.settings.descriptor
        )
        _cls, score = self.predict_features(feats)
        out: list[tuple[float, float] | None] = []
        owner_arr = np.array(owner)
        for gi, left0 in enumerate(lefts0):
            sel = owner_arr[:, 0] == gi
            per_shift = np.array([score[sel & (owner_arr[:, 1] == s)].mean() for s in shifts])
            best = int(np.argmax(per_shift))
            if per_shift[best] <= 0:
                out.append(None)
                continue
            offset = float(shifts[best])
            if 0 < best < len(shifts) - 1:
                a, b, c = per_shift[best - 1], per_shift[best], per_shift[best + 1]
                denom = a - 2 * b + c
                if denom < 0:
                    offset += 0.5 * (a - c) / denom * self.settings.grouping.scan_step_px
            u = float(np.clip(left0 + offset, 0, w - kp.window_width_px)) + kp.window_width_px / 2.0
            out.append((u, float(per_shift[best])))
        return out

    # ---- files -------------------------------------------------------------------------------
    def header(self) -> dict:
        return {
            "format": MODEL_FORMAT,
            "version": MODEL_VERSION,
            "classes": list(self.classes),
            "settings": dataclasses.asdict(self.settings),
            "gamma": self.model.gamma,
            "training": self.training,
        }

    def save(self, path: Path) -> None:
        """Write the model as .npz + JSON header, atomically."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        m = self.model
        arrays: dict[str, Any] = {
            "header": np.frombuffer(json.dumps(self.header()).encode(), np.uint8),
            "feature_min": m.feature_min,
            "feature_scale": m.feature_scale,
            "support_vectors": m.support_vectors,
            "pair_coef": m.pair_coef,
            "intercept": m.intercept,
        }
        if m.linear_w is not None:
            arrays["linear_w"] = m.linear_w
        tmp = path.with_name(f".{path.name}.partial")
        with tmp.open("wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path, expect_descriptor: str | None = None) -> TrunkDetector:
        """Read a model; ``expect_descriptor`` ('by-colour' / 'plus-colour') is checked if given."""
        path = Path(path)
        if not path.is_file():
            raise ModelError(f"{path}: no such model file (train one with `vitrude train`)")
        try:
            with np.load(path, allow_pickle=False) as data:
                header = json.loads(bytes(data["header"]).decode())
                arrays = {k: data[k] for k in data.files if k != "header"}
        except Exception as err:
            raise ModelError(
                f"{path}: not a readable vitrude model ({type(err).__name__}); retrain it with `vitrude train`"
            ) from None
        if header.get("format") != MODEL_FORMAT:
            raise ModelError(f"{path}: not a vitrude trunk-detector model")
        if header.get("version") != MODEL_VERSION:
            raise ModelError(
                f"{path}: model format version {header.get('version')}, this vitrude reads version {MODEL_VERSION}; retrain it"
            )
        settings = _settings_from_dict(header["settings"], path)
        if expect_descriptor is not None and settings.descriptor.name != expect_descriptor:
            raise ModelError(
                f"{path}: the model was trained with the {settings.descriptor.name!r} descriptor, not {expect_descriptor!r}"
            )
        current = DescriptorSettings(name=settings.descriptor.name)
        if (settings.descriptor.colour_quantiser, settings.descriptor.n_colours) != (
            current.colour_quantiser,
            current.n_colours,
        ):
            raise ModelError(
                f"{path}: the model uses colour quantiser {settings.descriptor.colour_quantiser!r}, this vitrude has {current.colour_quantiser!r}; retrain it"
            )
        classes = tuple(header["classes"])
        n_feat = settings.descriptor.n_features
        sv = arrays.get("support_vectors")
        if sv is None or sv.ndim != 2 or sv.shape[1] != n_feat or arrays["feature_min"].shape != (n_feat,):
            raise ModelError(
                f"{path}: arrays do not match the {settings.descriptor.name!r} descriptor ({n_feat} features)"
            )
        model = SvmModel(
            settings.svm,
            float(header["gamma"]),
            len(classes),
            arrays["feature_min"],
            arrays["feature_scale"],
            sv,
            arrays["pair_coef"],
            arrays["intercept"],
            arrays.get("linear_w"),
        )
        return cls(settings, classes, model, header.get("training", {}))


def with_grouping_assignments(settings: DetectorSettings, assignments: Sequence[str]) -> DetectorSettings:
    """``settings`` with ``grouping.KEY=VALUE`` assignments applied (``vitrude.config.
    with_assignments``): how trunk windows become instances may change at detection time; the
    descriptor, keypoints and SVM are the model's (ConfigError: retrain to change them)."""
    from vitrude.config import with_assignments
    from vitrude.errors import ConfigError

    for text in assignments:
        if not text.strip().startswith("grouping."):
            raise ConfigError(
                f"{text!r}: only grouping.* settings can be set when detecting (e.g. "
                "grouping.extent_from_texture=false); the descriptor, keypoints and SVM are the model's: retrain"
            )
    return with_assignments(settings, assignments)


def _settings_from_dict(data: dict, path: Path) -> DetectorSettings:
    from vitrude.config import from_mapping
    from vitrude.errors import ConfigError

    try:
        return from_mapping(DetectorSettings, data)
    except ConfigError as err:
        raise ModelError(f"{path}: model settings not understood ({err}); retrain it") from None


def group_trunk_windows(
    windows: WindowResult,
    rgb: NDArray[np.uint8],
    trunk_index: int,
    settings: DetectorSettings,
    stamp_ns: int,
    classes: tuple[str, ...],
    scan=None,
    edges: AxisImages | None = None,
) -> list[TrunkDetection]:
    """Trunk windows -> trunk instances, left to right (``_axis_instances``, duplicates
    suppressed, then ``extent_from_texture``: each widened over a lit side)."""
    if settings.grouping.refine_axis and edges is None:
        edges = axis_images(rgb, settings.grouping)
    found = _axis_instances(windows, _FrameInputs(rgb, trunk_index, settings, stamp_ns, classes, scan, edges))
    return _widened(_suppressed(found, settings.grouping.merge_px), edges, settings.grouping)


class _FrameInputs(NamedTuple):
    """What grouping a frame's trunk windows reads besides the windows (``group_trunk_windows``'s
    arguments)."""

    rgb: NDArray[np.uint8]
    trunk_index: int
    settings: DetectorSettings
    stamp_ns: int
    classes: tuple[str, ...]
    scan: Any = None
    edges: AxisImages | None = None


def _axis_instances(windows: WindowResult, frame: _FrameInputs) -> list[_Instance]:
    """Trunk windows -> trunk instances with the axes they were measured on: windows whose
    centre columns lie within ``column_gap_px`` of each other form one trunk; its column is the
    score-weighted mean centre, refined by ``scan`` (the detector's fine horizontal scan) when
    given, then (``refine_axis``) by the edge-pair axis fit of :mod:`vitrude.detect.axis` over
    the group's rows, which also confirms it (``require_axis``); further axes in the group's
    columns are trunks too (``extra_axis_support``). The base is mid-way down the group's lowest
    window when the window below it is floor (4 classes) or not a trunk. The column is given at
    the lowest row of the fitted axis (``TrunkDetection.v_px``), near the base, and its width is
    the axis's edge pair's. ``edges``: the frame's axis images (None: no axis fit)."""
    rgb, trunk_index, settings, stamp_ns, classes, scan, edges = frame
    kp = settings.keypoints
    grouping = settings.grouping
    is_trunk = windows.classes == trunk_index
    if not np.any(is_trunk):
        return []
    corners = windows.corners_rc[is_trunk]
    scores = windows.trunk_score[is_trunk]
    centres_u = corners[:, 1] + kp.window_width_px / 2.0
    groups = _column_groups(centres_u, grouping.column_gap_px)
    floor_index = classes.index("floor") if "floor" in classes else None
    scanned = scan([corners[g] for g in groups]) if scan is not None else [None] * len(groups)
    out = []
    for g, refined in zip(groups, scanned, strict=True):
        if scan is not None and refined is None:
            continue  # no sideways shift of these windows scores as a trunk
        w = np.maximum(scores[g], 1e-6)
        u = float(np.sum(centres_u[g] * w) / np.sum(w))
        score = float(scores[g].max())
        top = int(corners[g, 0].min())
        bottom = int(corners[g, 0].max()) + kp.window_height_px
        if refined is not None:
            u, score = refined
        v_base = _base_row(windows, corners[g], bottom, trunk_index, floor_index, kp, rgb.shape[0])
        if edges is None:
            out.append(_Instance(TrunkDetection(stamp_ns, u, v_base, score), None))
            continue
        axis, stakes = _trunk_axis(edges, u, top, bottom, grouping)
        if axis is None:
            if not grouping.require_axis:
                out.append(_Instance(TrunkDetection(stamp_ns, u, v_base, score), None))
            continue
        extras = _extra_axes(edges, axis, float(np.mean(centres_u[g])), top, bottom, grouping, stakes)
        if grouping.stake_extras:
            extras = [e for e in extras if not is_stake_beside(e, axis, grouping)]
        # the column at the lowest band of the axis (extrapolating to the base row costs 4
        # points of precision); the base where the trunk's edges end, when the windows agree
        for a in [axis, *extras]:
            base = _edge_base_row(edges, a, v_base, grouping.base_agree_px)
            u_base = None if base is None else float(a.u_at(base))
            out.append(_Instance(TrunkDetection(stamp_ns, a.u_px, base, score, "trunk", a.v_px, a.width_px, u_base), a))
    return out


class _Instance(NamedTuple):
    """A trunk instance and the axis it was measured on (None: no axis fit)."""

    detection: TrunkDetection
    axis: TrunkAxis | None


def _widened(instances: list[_Instance], edges: AxisImages | None, grouping: GroupingSettings) -> list[TrunkDetection]:
    """The instances' detections, each widened over a lit side of its axis
    (``vitrude.detect.axis.texture_extent``) when the frame's ``edges`` carry the images for it
    (``extent_from_texture``): its column at the same row, width and base column."""
    if edges is None or edges.bark is None:
        return [i.detection for i in instances]
    out = []
    for d, axis in instances:
        if axis is not None:
            wide = texture_extent(edges.bark, axis, grouping.axis.band_px, grouping.extent)
            if wide is not axis:
                u_base = None if d.v_base_px is None else float(wide.u_at(d.v_base_px))
                d = dataclasses.replace(d, u_px=wide.u_px, width_px=wide.width_px, u_base_px=u_base)
        out.append(d)
    return out


def trunk_axis_at(
    edges: AxisImages, u_px: float, top: int, bottom: int, grouping: GroupingSettings = GroupingSettings()
) -> TrunkAxis | None:
    """The axis of the trunk near column ``u_px`` over rows ``top``..``bottom`` as the detector
    measures it (the edge-pair fit searched ``axis_search_px`` either side, then widened over a
    lit side when ``edges`` carry the images for it); None when no axis is confirmed. For a
    column known otherwise (a mask, a click) in place of the classifier's windows."""
    axis, _stakes = _trunk_axis(edges, u_px, top, bottom, grouping)
    if axis is None or edges.bark is None:
        return axis
    return texture_extent(edges.bark, axis, grouping.axis.band_px, grouping.extent)


def _trunk_axis(
    edges: AxisImages, u_px: float, top: int, bottom: int, grouping: GroupingSettings
) -> tuple[TrunkAxis | None, tuple[TrunkAxis, ...]]:
    """The edge-pair axis searched ``axis_search_px`` about column ``u_px`` (None: none
    confirmed), a stake beside a trunk passed over for the trunk (``trunk_beside_stake``), and
    the stakes passed over."""
    axis = fit_axis(
        band_votes(edges.gx, u_px, top, bottom, grouping.axis_search_px, grouping.axis, foliage=edges.foliage),
        grouping.axis,
    )
    if axis is None:
        return None, ()
    return trunk_beside_stake(edges, axis, u_px, top, bottom, grouping)


def _edge_base_row(edges: AxisImages, axis: TrunkAxis, window_base: float | None, agree_px: float) -> float | None:
    """The base row where the trunk's side edges end (``vitrude.detect.axis.base_row``), kept
    only when the windows saw floor below the trunk and put its base within ``agree_px`` (the
    window estimate is +- 17 px; the edges' end is +- 3 px when it agrees, but stops early on
    trunks whose lower part fades into the soil)."""
    if window_base is None:
        return None
    base = base_row(edges.gx, axis)
    return base if base is not None and abs(base - window_base) <= agree_px else None


def _column_groups(centres_u: NDArray[np.float64], gap_px: float) -> list[list[int]]:
    """Indices of the windows grouped left to right: a window whose centre lies within
    ``gap_px`` of the previous one joins its group."""
    order = np.argsort(centres_u)
    groups: list[list[int]] = [[int(order[0])]]
    for idx in order[1:]:
        if centres_u[idx] - centres_u[groups[-1][-1]] <= gap_px:
            groups[-1].append(int(idx))
        else:
            groups.append([int(idx)])
    return groups


def is_stake_beside(axis: TrunkAxis, other: TrunkAxis, grouping: GroupingSettings) -> bool:
    """Whether ``axis`` is a stake beside the trunk ``other``: ``other`` at least
    ``stake_width_ratio`` times as wide, its lowest band level with ``axis``'s or at most
    ``stake_base_gap_px`` below it (the two on the same ground; a narrow trunk of a row behind
    stands higher) and on at least ``stake_support_fraction`` of ``axis``'s bands."""
    r = grouping.stake_width_ratio
    return (
        r > 0
        and other.width_px >= r * axis.width_px
        and 0.0 <= other.v_px - axis.v_px <= grouping.stake_base_gap_px
        and other.support >= grouping.stake_support_fraction * axis.support
    )


def trunk_beside_stake(
    edges: AxisImages, axis: TrunkAxis, u_px: float, top: int, bottom: int, grouping: GroupingSettings
) -> tuple[TrunkAxis, tuple[TrunkAxis, ...]]:
    """The trunk for a first ``axis`` fitted about column ``u_px``: the next axis of the same
    search (clear of ``axis``) when ``axis`` is a stake beside it (``is_stake_beside``), with
    the stake (for the further axes to keep clear of); else ``axis`` and no stake."""
    r = grouping.stake_width_ratio
    if r <= 0 or r * axis.width_px > 2 * grouping.axis_search_px:  # no pair of the search that wide
        return axis, ()
    votes = band_votes(
        edges.gx, u_px, top, bottom, grouping.axis_search_px, grouping.axis, exclude=(axis,), foliage=edges.foliage
    )
    other = fit_axis(votes, grouping.axis)
    if other is not None and is_stake_beside(axis, other, grouping):
        return other, (axis,)
    return axis, ()


def _extra_axes(
    edges: AxisImages,
    first: TrunkAxis,
    u_lattice: float,
    top: int,
    bottom: int,
    grouping: GroupingSettings,
    stakes: tuple[TrunkAxis, ...] = (),
) -> list[TrunkAxis]:
    """Further trunks in the same windows (trunks closer than a window width): axes within
    ``extra_search_px`` of the group's lattice column, each clear of the ones found (and of
    ``stakes``), on at least ``extra_axis_support`` bands of stronger edges, reaching down to
    within ``extra_max_rise_px`` of the first axis's lowest band (an axis that stops higher is
    texture above the trunks: canopy, bank)."""
    if grouping.extra_axis_support <= 0:
        return []
    wide = dataclasses.replace(
        grouping.axis, max_shift_px=float(grouping.extra_search_px), min_edge=grouping.extra_min_edge
    )
    found = [first, *stakes]
    for _ in range(grouping.max_extra_axes):
        votes = band_votes(
            edges.gx,
            u_lattice,
            top,
            bottom,
            grouping.extra_search_px,
            wide,
            exclude=tuple(found),
            foliage=edges.foliage,
        )
        extra = fit_axis(votes, wide)
        if extra is None or extra.support < grouping.extra_axis_support:
            break
        if extra.v_px < first.v_px - grouping.extra_max_rise_px:
            break
        found.append(extra)
    return found[1 + len(stakes) :]


def _suppressed(instances: list[_Instance], merge_px: float, overlap_px: float = 2.0) -> list[_Instance]:
    """Neighbouring lattice columns (and the shifted lattice) often refine onto the same trunk:
    of instances closer than ``merge_px`` to each other, or whose measured extents (``width_px``
    about ``u_px``) overlap by more than ``overlap_px``, keep the strongest; left to right."""
    kept: list[_Instance] = []
    for i in sorted(instances, key=lambda i: -i.detection.score):
        d = i.detection
        if all(
            abs(d.u_px - k.u_px) >= max(merge_px, 0.5 * ((d.width_px or 0.0) + (k.width_px or 0.0)) - overlap_px)
            for k in (j.detection for j in kept)
        ):
            kept.append(i)
    return sorted(kept, key=lambda i: i.detection.u_px)


@dataclass(frozen=True)
class AxisImages:
    """What the axis fit reads of a frame: (H, W) horizontal gradient of the (slightly
    blurred) grey image, (H, W) excess green (None when the foliage test is off) and the
    (H, W, 3) ``_bark_images`` a lit side is found on (None unless ``extent_from_texture``)."""

    gx: NDArray[np.float32]
    foliage: NDArray[np.float32] | None
    bark: NDArray[np.float32] | None = None


def axis_images(
    rgb: NDArray[np.uint8], grouping: GroupingSettings, gray: NDArray[np.uint8] | None = None
) -> AxisImages:
    """The frame's ``AxisImages`` for the grouping's blur and foliage test (``gray``: the
    frame's grey image when already computed)."""
    foliage = excess_green(rgb) if grouping.axis.max_foliage < 1.0 else None
    bark = _bark_images(rgb, grouping.edge_blur_px, gray) if grouping.extent_from_texture else None
    return AxisImages(_horizontal_gradient(rgb, grouping.edge_blur_px, gray), foliage, bark)


def _bark_images(rgb: NDArray[np.uint8], blur_px: float, gray: NDArray[np.uint8] | None = None) -> NDArray[np.float32]:
    """(H, W, 3) what tells a lit side's bark (``texture_extent``): the |vertical central
    difference| of the grey image (no blur, no smoothing across columns: bark's spots and
    fissures, which a trunk's vertical sides do not add to), then CIELAB a*, b* (OpenCV's 8-bit
    scale: a*, b* units, offset 128) after a Gaussian blur of ``blur_px`` sigma."""
    grey = (cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if gray is None else gray).astype(np.float32)
    blurred = cv2.GaussianBlur(rgb, (0, 0), blur_px) if blur_px > 0 else rgb
    out = cv2.cvtColor(blurred, cv2.COLOR_RGB2LAB).astype(np.float32)
    out[:, :, 0] = np.abs(cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=1))  # in place of L*
    return out


def _horizontal_gradient(
    rgb: NDArray[np.uint8], blur_px: float = 0.0, gray: NDArray[np.uint8] | None = None
) -> NDArray[np.float32]:
    """(H, W) 3 x 3 Sobel x of the grey image after a Gaussian blur of ``blur_px`` sigma (none
    at 0), float32."""
    grey = (cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if gray is None else gray).astype(np.float32)
    if blur_px > 0:
        grey = f32(cv2.GaussianBlur(grey, (0, 0), blur_px))
    return f32(cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3))


def _base_row(
    windows: WindowResult,
    corners: NDArray[np.int64],
    lowest_bottom: int,
    trunk_index: int,
    floor_index: int | None,
    kp: KeypointSettings,
    height: int,
) -> float | None:
    if lowest_bottom >= height:
        return None
    # the base lies about mid-way down the lowest trunk window (measured on the default run:
    # its bottom is 51 px below the true base, robust spread 17 px)
    bottom = lowest_bottom - kp.window_height_px // 2
    lowest = corners[np.argmax(corners[:, 0])]
    below = (np.abs(windows.corners_rc[:, 1] - lowest[1]) <= kp.spacing_px // 2) & (
        windows.corners_rc[:, 0] > lowest[0]
    )
    if not np.any(below):
        return float(bottom) if floor_index is None else None
    nearest = np.argmin(np.where(below, windows.corners_rc[:, 0], np.iinfo(np.int64).max))
    cls = windows.classes[nearest]
    if floor_index is not None:
        return float(bottom) if cls == floor_index else None
    return float(bottom) if cls != trunk_index else None
