"""Instances: IoU merge on hand-made maps, metrics, segmentation and motion on synthetic inputs."""

import numpy as np
import pytest

from creste_lab.labels.instances import (
    FeatureGeometrySegmenter,
    adjusted_rand_index,
    best_match_iou,
    make_contiguous,
    merge_instance_maps,
    moving_points,
    point_iou_matrix,
)


def test_merge_threshold_and_fresh_ids():
    a = np.zeros((1, 20), int)
    a[0, :10] = 1
    # b1 overlaps a1 in 2 of 10+10-2=18 cells → IoU 0.11 < 0.2: a new instance.
    b = np.zeros((1, 20), int)
    b[0, 8:18] = 4
    out = merge_instance_maps(a, b)
    assert out[0, :10].tolist() == [1] * 10 and out[0, 10:18].tolist() == [2] * 8 and out[0, 18:].sum() == 0
    # With overlap 5 of 15 (IoU 0.33) it merges into instance 1.
    b2 = np.zeros((1, 20), int)
    b2[0, 5:15] = 9
    assert merge_instance_maps(a, b2)[0, :15].tolist() == [1] * 15
    # The same case merges at threshold 0.3 but not at 0.4.
    assert merge_instance_maps(a, b2, iou_threshold=0.4)[0, 10:15].tolist() == [2] * 5


def test_merge_is_greedy_one_to_one():
    a = np.array([[1, 1, 1, 1, 2, 2, 0, 0]])
    # New label 5 overlaps anchor 1 strongly; label 6 overlaps anchor 1 less and anchor 2 enough.
    b = np.array([[5, 5, 5, 6, 6, 6, 6, 0]])
    out = merge_instance_maps(a, b)
    # 5→1 (IoU 0.75); 6 can't take 1 any more → 2 (IoU 2/4 = 0.5): cell 6 becomes 2.
    assert out.tolist() == [[1, 1, 1, 1, 2, 2, 2, 0]]


def test_merge_anchor_priority_and_shapes():
    a = np.array([[1, 0]])
    b = np.array([[3, 3]])
    assert merge_instance_maps(a, b).tolist() == [[1, 1]]
    with pytest.raises(ValueError, match="shapes differ"):
        merge_instance_maps(a, np.zeros((2, 2), int))


def test_contiguous_and_iou_matrix():
    assert make_contiguous(np.array([[0, 9], [9, 4]])).tolist() == [[0, 2], [2, 1]]
    ia, ib, iou = point_iou_matrix(np.array([1, 1, 2, 0]), np.array([3, 3, 3, 3]))
    assert ia.tolist() == [1, 2] and ib.tolist() == [3] and iou[:, 0].tolist() == [0.5, 0.25]


def test_metrics_known_values():
    t = np.array([1, 1, 2, 2, 0])
    assert adjusted_rand_index(t, np.array([7, 7, 3, 3, 9])) == pytest.approx(1.0)
    assert adjusted_rand_index(np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1])) < 0
    m, per = best_match_iou(np.array([5, 5, 5, 0, 0]), np.array([1, 1, 0, 2, 2]))
    assert per.tolist() == [pytest.approx(2 / 3), 0.0] and m == pytest.approx(1 / 3)


def test_segmenter_separates_feature_regions_and_geometry():
    r = np.random.default_rng(0)
    h, w, C = 8, 10, 16
    f = np.zeros((h, w, C), np.float32)
    f[:, :5, 0] = 1.0
    f[:, 5:, 1] = 1.0
    f += 0.05 * r.standard_normal(f.shape).astype(np.float32)
    img = np.zeros((56, 70, 3), np.uint8)
    seg = FeatureGeometrySegmenter(min_size_patches=2).static_masks(img, features=f)
    assert seg.min() >= 1
    left, right = seg[:, :30], seg[:, 40:]
    assert len(np.unique(left)) == 1 and len(np.unique(right)) == 1 and left[0, 0] != right[0, 0]
    with pytest.raises(ValueError, match="patch features"):
        FeatureGeometrySegmenter().static_masks(img)


def test_moving_points():
    p = np.array([[0, 0, 0], [5, 0, 0.0]])
    other = np.array([[0.1, 0, 0], [7, 0, 0.0]])
    assert moving_points(p, [other], 0.3).tolist() == [False, True]
    assert moving_points(p, [], 0.3).tolist() == [False, False]
    with pytest.raises(ValueError, match="2 origins for 1 other scans"):
        moving_points(p, [other], 0.3, origins_ref=[np.zeros(3), np.zeros(3)])


def _wall(x, y=(-3, 3), z=(-1, 2), step=0.1):
    yy, zz = np.meshgrid(np.arange(*y, step), np.arange(*z, step))
    return np.c_[np.full(yy.size, float(x)), yy.ravel(), zz.ravel()]


def test_seen_through_needs_every_ray_of_the_cone_to_reach_past_the_point():
    from creste_lab.labels.instances import seen_through

    o = np.zeros(3)
    wall = _wall(10.0)
    q = np.array([[5.0, 0.0, 0.0], [9.8, 0.0, 0.0], [0.0, 0.0, 5.0]])
    # Free space at 5 m (the wall is 10 m away); the wall itself (within the margin); straight up: no ray, no evidence.
    assert seen_through(q, wall, o).tolist() == [True, False, False]
    # An occluder at 3 m in front: the space at 5 m was never observed.
    occluder = _wall(3.0, y=(-0.5, 0.5), z=(-0.5, 0.5))
    assert seen_through(q[:1], np.concatenate([wall, occluder]), o).tolist() == [False]
    # Seen from another origin, the ray to (5, 0, 0) now ends at the wall behind it too.
    assert seen_through(q[:1], wall, np.array([0.0, 2.0, 0.0])).tolist() == [True]
    # A narrower margin than the 0.2 m to the wall makes the wall point "seen through".
    assert seen_through(q[1:2], wall, o, margin_m=0.1).tolist() == [True]


def test_free_space_keeps_a_mover_and_drops_a_surface_sampled_elsewhere():
    # A canopy band the other scan sampled 0.4 m higher (another beam from another pose): unexplained within
    # 0.3 m, but never seen through, so not moving. A point where the other scan saw the wall behind: moving.
    canopy_now = np.c_[np.full(31, 8.0), np.linspace(-1.5, 1.5, 31), np.full(31, 1.5)]
    canopy_then = canopy_now + [0.0, 0.0, 0.4]
    mover = np.array([[5.0, -2.0, 0.0]])
    other = np.concatenate([canopy_then, _wall(12.0, y=(-6, 6), z=(-1, 0.5))])
    ref = np.concatenate([canopy_now, mover])
    plain = moving_points(ref, [other], 0.3)
    assert plain[:31].all() and plain[31]
    checked = moving_points(ref, [other], 0.3, origins_ref=[np.zeros(3)])
    assert not checked[:31].any() and checked[31]


def test_merge_overlap_only_matches_a_surface_seen_further():
    # The anchor sees cells 0..3 of a surface, the new map sees 0..19 of it: plain IoU 4/20 < 0.2 is a miss
    # with threshold 0.25; on the overlap the IoU is 1.
    a = np.zeros((1, 20), int)
    a[0, :4] = 1
    b = np.full((1, 20), 3)
    assert merge_instance_maps(a, b, iou_threshold=0.25).max() == 2
    assert merge_instance_maps(a, b, iou_threshold=0.25, overlap_only=True).tolist() == [[1] * 20]


def _box(cx, cy, w, h, step=0.05):
    xs = np.arange(cx - w / 2, cx + w / 2, step)
    zs = np.arange(-0.7, -0.75 + h, step)
    front = np.array([[cx - w / 2, y, z] for y in np.arange(cy - w / 2, cy + w / 2, step) for z in zs])
    side = np.array([[x, cy - w / 2, z] for x in xs for z in zs])
    return np.concatenate([front, side])


def test_dynamic_instances_find_the_moving_box_not_the_static_pole():
    from creste_lab.geometry import T_CAM_FROM_ROBOT_AXES, BevGrid, intrinsics_from_fov
    from creste_lab.labels.instances import (
        DynamicConfig,
        FeatureGeometrySegmenter,
        InstanceSource,
        detect_people,
        dynamic_instances,
    )
    from creste_lab.types import Calibration

    r = np.random.default_rng(0)
    gx, gy = np.meshgrid(np.arange(1, 12, 0.15), np.arange(-6, 6, 0.15))
    ground = np.c_[gx.ravel(), gy.ravel(), -0.75 + 0.01 * r.standard_normal(gx.size)]
    pole = _box(6.0, 2.0, 0.3, 1.5)
    mover_now, mover_then, mover_later = _box(5.0, -2.0, 0.5, 1.7), _box(5.0, -3.5, 0.5, 1.7), _box(5.0, -0.5, 0.5, 1.7)
    scan = np.concatenate([ground, pole, mover_now]).astype(np.float32)
    others = [np.concatenate([ground, pole, mover_then]), np.concatenate([ground, pole, mover_later])]
    cal = Calibration(intrinsics_from_fov(160, 120, 100.0), 160, 120, T_CAM_FROM_ROBOT_AXES.copy())
    img = np.zeros((120, 160, 3), np.uint8)
    d = dynamic_instances(
        scan,
        cal,
        img,
        r,
        others_ref=others,
        others_origin_ref=[np.zeros(3), np.zeros(3)],
        grid=BevGrid.centred(128, 128, 0.2),
        cfg=DynamicConfig(use_people_detector=False, ransac_iterations=200),
    )
    n_g, n_p = len(ground), len(pole)
    assert (d.point_instance[:n_g] > 0).mean() < 0.01
    assert (d.point_instance[n_g : n_g + n_p] > 0).sum() == 0
    above = scan[n_g + n_p :, 2] > -0.45  # lower points count as ground / low clutter (the reference's z > −0.5 m)
    assert (d.point_instance[n_g + n_p :][above] > 0).mean() > 0.95
    assert set(np.unique(d.point_instance[n_g + n_p :])) <= {0, 1} and d.point_class[-1] == 1  # narrow → pedestrian
    assert d.nonground[n_g + n_p :][above].all() and d.nonground[:n_g].mean() < 0.01
    assert (d.image_ids > 0).any()
    # Without the other scans there is no motion cue, hence nothing dynamic.
    assert (
        dynamic_instances(
            scan, cal, img, r, cfg=DynamicConfig(use_people_detector=False, ransac_iterations=200)
        ).point_instance
        == 0
    ).all()
    # The free-space check needs the other scans' origins (and is off with motion_free_space=False).
    with pytest.raises(ValueError, match="others_origin_ref"):
        dynamic_instances(scan, cal, img, r, others_ref=others, cfg=DynamicConfig(use_people_detector=False, ransac_iterations=200))
    plain = dynamic_instances(scan, cal, img, r, others_ref=others,
                              cfg=DynamicConfig(use_people_detector=False, ransac_iterations=200, motion_free_space=False))  # fmt: skip
    assert (plain.point_instance[n_g + n_p :][above] > 0).mean() > 0.95
    assert detect_people(img).shape == (0, 4)
    assert isinstance(FeatureGeometrySegmenter(), InstanceSource)
    with pytest.raises(ValueError, match="no points"):
        dynamic_instances(np.zeros((0, 4), np.float32), cal, img, r)
