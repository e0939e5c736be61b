"""Real pixels (28 ZOD frames from the visin-fusion wheel): the teacher separates vehicles, masks overlap them."""

import logging

import cv2
import numpy as np
import pytest
from scipy import ndimage

from creste_lab.labels.instances import FeatureGeometrySegmenter, best_match_iou
from creste_lab.labels.teacher import load_teacher

from .conftest import HAS_VISIN

pytestmark = pytest.mark.skipif(not HAS_VISIN, reason="visin-fusion wheel not installed")
log = logging.getLogger(__name__)

INPUT_HW = (182, 336)  # 13 × 24 patches: cheap on CPU
GRID_WH = (85, 48)  # probe grid (1/4 of the 341 × 192 frames)


@pytest.fixture(scope="module")
def zod():
    from creste_lab.labels.evaluate import zod_frames

    return zod_frames()


def _probe_data(teacher, frames):
    feats, targets = [], []
    for f in frames:
        F = teacher.features(f.image_rgb, input_hw=INPUT_HW).features
        feats.append(cv2.resize(F, GRID_WH, interpolation=cv2.INTER_LINEAR))
        lab = cv2.resize(f.labels, GRID_WH, interpolation=cv2.INTER_NEAREST)
        y = (lab == 2).astype(np.float64)
        y[lab == 1] = np.nan
        targets.append(y)
    return feats, targets


@pytest.mark.slow
def test_linear_probe_beats_random_weights_on_vehicle_iou(teacher, zod):
    from creste_lab.labels.evaluate import fit_linear_probe, probe_iou

    # The frames with the most vehicle pixels, alternately for fitting and testing.
    order = np.argsort([-(f.labels == 2).mean() for f in zod])[:12]
    train, test = [zod[i] for i in order[0::2]], [zod[i] for i in order[1::2]]
    ious = {}
    for name, t in (("dinov2", teacher), ("random", load_teacher(random_seed=0))):
        Xtr, ytr = _probe_data(t, train)
        Xte, yte = _probe_data(t, test)
        ious[name] = probe_iou(fit_linear_probe(Xtr, ytr), Xte, yte)
    log.info("ZOD vehicle probe IoU on held-out frames: %s", ious)
    assert ious["dinov2"] > 0.2
    assert ious["dinov2"] > ious["random"] + 0.15


def test_default_instance_masks_overlap_real_vehicles(teacher, zod):
    seg = FeatureGeometrySegmenter()
    order = np.argsort([-(f.labels == 2).mean() for f in zod])[:6]
    per = []
    for i in order:
        f = zod[i]
        masks = seg.static_masks(f.image_rgb, features=teacher.features(f.image_rgb, input_hw=INPUT_HW).features)
        cars, _ = ndimage.label(f.labels == 2)
        _, best = best_match_iou(masks, cars, min_size=300)
        per.extend(best.tolist())
    mean = float(np.mean(per))
    log.info("ZOD vehicle best-match IoU of the default masks: %.3f over %d vehicles", mean, len(per))
    assert len(per) >= 6 and mean > 0.25
