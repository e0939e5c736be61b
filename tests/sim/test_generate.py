"""The generated sample sequence: reproducible, readable through the CODa reader, sensors consistent."""

from __future__ import annotations

import json

import numpy as np
import pytest

from creste_lab.data.coda import CodaDataset
from creste_lab.data.groundtruth import bev_layer, load_ground_truth
from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root
from creste_lab.geometry import project_lidar_to_image, transform_points
from creste_lab.sim.generate import GENERATOR_VERSION, GenerateSpec, generate_sequence, verify_manifest


@pytest.fixture(scope="module")
def sample():
    root = sample_root()
    return root, CodaDataset(root), load_ground_truth(root, SAMPLE_SEQUENCE)


def test_manifest_describes_every_file(sample):
    root, ds, _ = sample
    m = json.loads((root / "manifest.json").read_text())
    assert m["generator_version"] == GENERATOR_VERSION
    assert m["spec"]["preset"] == "lab" and m["spec"]["num_frames"] >= 60
    on_disk = {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and p.name != "manifest.json"}
    assert on_disk == set(m["files"])
    assert sum(f["bytes"] for f in m["files"].values()) < 30 * 2**20


def test_sample_reads_through_the_coda_reader(sample):
    _, ds, gt = sample
    frames = ds.frames(SAMPLE_SEQUENCE)
    assert frames == list(range(len(frames))) and len(frames) >= 60
    traj = ds.poses(SAMPLE_SEQUENCE)
    assert len(traj) == len(frames)
    assert np.allclose(np.diff(traj.timestamps_s), 0.1)
    f = ds.frame(SAMPLE_SEQUENCE, frames[-1])
    assert f.image_rgb.shape == (256, 306, 3) and f.gps is not None
    # The robot drives the expert path: every pose lies on it (within the smoothing tolerance).
    d = np.linalg.norm(traj.xyz_m[:, None, :2] - gt.expert_xy_m[None], axis=-1).min(1)
    assert d.max() < 0.1


@pytest.mark.parametrize("k", [0, 35, 70])
def test_sensors_agree_on_sample_frames(sample, k):
    _, ds, gt = sample
    f = ds.frame(SAMPLE_SEQUENCE, k)
    pr = project_lidar_to_image(f.points_lidar, f.calib.K, f.calib.T_cam_lidar, f.calib.height_px, f.calib.width_px)
    depth = gt.frame(k)["camera_depth_mm"].astype(np.float64) / 1000.0
    uv = pr.uv[pr.kept]
    x = np.clip(uv[:, 0] - 0.5, 0, depth.shape[1] - 1.001)
    y = np.clip(uv[:, 1] - 0.5, 0, depth.shape[0] - 1.001)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    taps = np.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]])
    d = (taps[0] * (1 - fx) + taps[1] * fx) * (1 - fy) + (taps[2] * (1 - fx) + taps[3] * fx) * fy
    ok = (taps > 0).all(0)
    rel = np.abs(pr.depth_of_point_m[pr.kept][ok] - d[ok]) / d[ok]
    assert ok.sum() > 500
    assert np.median(rel) < 0.01
    # Points on the ground sit on the heightmap.
    lid_terr = gt.frame(k)["lidar_terrain"]
    pts_w = transform_points(f.T_world_lidar, f.points_lidar[:, :3].astype(np.float64))
    # lidar_terrain is per sweep slot; valid returns are the non-zero rows, in order.
    raw = ds.scan(SAMPLE_SEQUENCE, k, raw=True)
    valid = np.any(raw != 0, axis=1)
    ground = np.isin(lid_terr[valid], [1, 2, 3, 4, 5, 6, 9])
    surf = gt.world.sample("height_m", pts_w[ground, :2])
    assert np.median(np.abs(pts_w[ground, 2] - surf)) < 0.02


def test_gps_error_is_bounded_and_reasonable(sample):
    _, ds, _ = sample
    traj = ds.poses(SAMPLE_SEQUENCE)
    meta = ds.meta(SAMPLE_SEQUENCE)
    from creste_lab.geo import GeoFrame

    geo = GeoFrame(**meta["geo"])
    fixes = [ds.frame(SAMPLE_SEQUENCE, k).gps for k in range(0, len(traj), 10)]
    x, y = geo.to_local(np.array([g.lon_deg for g in fixes]), np.array([g.lat_deg for g in fixes]))
    err = np.hypot(x - traj.xyz_m[::10, 0], y - traj.xyz_m[::10, 1])
    assert err.max() < 6 * fixes[0].sigma_m and err.max() > 0.01


def test_bev_ground_truth_is_walkable_under_the_robot(sample):
    _, ds, gt = sample
    from creste_lab.config import get_preset

    grid = get_preset("lab").bev.grid
    f = ds.frame(SAMPLE_SEQUENCE, 10)
    cost = bev_layer(gt.world, "cost", f.T_world_lidar, grid, fill=np.inf)
    r, c = (int(v) for v in grid.origin_cell)
    assert np.isfinite(cost[r, c]) and cost[r, c] <= 3.0


@pytest.mark.slow
def test_seeds_differ_and_repeat(tmp_path):
    a = generate_sequence(GenerateSpec(num_frames=2, seed=3, sequence="a"), tmp_path / "a", progress=False)
    b = generate_sequence(GenerateSpec(num_frames=2, seed=3, sequence="a"), tmp_path / "b", progress=False)
    c = generate_sequence(GenerateSpec(num_frames=2, seed=4, sequence="a"), tmp_path / "c", progress=False)
    fa, fb, fc = (json.loads(p.read_text())["files"] for p in (a, b, c))
    assert fa == fb
    img = "2d_rect/cam0/a/2d_rect_cam0_a_0.jpg"
    assert fa[img] != fc[img]


@pytest.mark.slow
def test_agent_counts_override_the_preset_and_are_recorded(tmp_path):
    from creste_lab.sim.generate import plan_drive

    assert len(plan_drive(GenerateSpec(num_frames=2)).agents.tracks) == 30 + 10  # the lab preset's counts
    crowd = plan_drive(GenerateSpec(num_frames=2, num_pedestrians=120, num_cars=0)).agents.tracks
    assert len(crowd) == 120
    assert "num_pedestrians" not in GenerateSpec().to_dict()  # manifests without an override read as before
    m = generate_sequence(GenerateSpec(num_frames=1, num_pedestrians=5, num_cars=1), tmp_path / "c", progress=False)
    spec = json.loads(m.read_text())["spec"]
    assert (spec["num_pedestrians"], spec["num_cars"]) == (5, 1)
    assert GenerateSpec(**spec) == GenerateSpec(num_frames=1, num_pedestrians=5, num_cars=1)
    assert len(json.loads((tmp_path / "c" / "sim_gt" / "0" / "agents.json").read_text())["agents"]) == 6


def test_bad_spec():
    with pytest.raises(ValueError, match="num_pedestrians"):
        GenerateSpec(num_pedestrians=-1)
    with pytest.raises(ValueError, match="num_frames"):
        GenerateSpec(num_frames=0)
    with pytest.raises(ValueError, match="image_format"):
        GenerateSpec(image_format="bmp")
    with pytest.raises(ValueError, match="style_seed"):
        GenerateSpec(style_seed=-2)
    with pytest.raises(ValueError, match="valid areas"):
        generate_sequence(GenerateSpec(area="atlantis", num_frames=1), "/nonexistent/never", progress=False)


@pytest.mark.slow
def test_sample_regenerates():
    # Byte for byte on the CPU that wrote it; another CPU's vector units round in other last bits (seen: poses,
    # GPS, two LiDAR sweeps and the smoothed expert path), which the content comparison must accept.
    report = verify_manifest(sample_root())
    assert report.ok, report.different
    assert len(report.identical) > len(report.close)


def _regenerated_pair(tmp_path):
    spec = GenerateSpec(num_frames=2, seed=5)
    a = generate_sequence(spec, tmp_path / "a", progress=False).parent
    b = generate_sequence(spec, tmp_path / "b", progress=False).parent
    return a, b


def _rewrite(root, rel, data: bytes):
    """Replace a file in a regenerated copy and record its new hash, as a regeneration on another CPU would."""
    from creste_lab.sim.generate import file_sha256

    (root / rel).write_bytes(data)
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["files"][rel]["sha256"] = file_sha256(root / rel)
    (root / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.slow
def test_compare_regenerated_accepts_last_bit_changes_and_rejects_real_ones(tmp_path):
    from creste_lab.sim.generate import compare_regenerated

    a, b = _regenerated_pair(tmp_path)
    report = compare_regenerated(a, b)
    assert report.ok and not report.close and len(report.identical) == len(json.loads((a / "manifest.json").read_text())["files"])

    scan = "3d_raw/os1/0/3d_raw_os1_0_1.bin"
    pps = json.loads((a / "meta" / "0.json").read_text())["points_per_sweep"]
    raw = np.fromfile(a / scan, dtype="<f4").reshape(pps, -1)
    bumped = raw.copy()
    bumped[:, :3] = np.nextafter(bumped[:, :3], np.float32(np.inf))  # one ulp on every coordinate
    hit = np.flatnonzero(np.abs(raw[:, :3]).sum(1) > 0)
    bumped[hit[: max(1, pps // 1000)], :3] += 0.5  # a few grazing rays land elsewhere (< 0.5 %)
    _rewrite(b, scan, bumped.astype("<f4").tobytes())
    poses = "poses/dense/0.txt"
    rows = np.loadtxt(a / poses, ndmin=2)
    _rewrite(b, poses, "".join(" ".join(repr(float(v)) for v in r) + "\n" for r in rows * (1 + 1e-14)).encode())
    report = compare_regenerated(a, b)
    assert report.ok and set(report.close) == {scan, poses}, report
    assert "LiDAR slots differ" in report.close[scan]

    moved = raw.copy()
    moved[hit[: len(hit) // 10], :3] += 0.5  # a tenth of the returns moved: a real change
    _rewrite(b, scan, moved.astype("<f4").tobytes())
    _rewrite(b, poses, "".join(" ".join(repr(float(v)) for v in r) + "\n" for r in rows + 1e-3).encode())
    report = compare_regenerated(a, b)
    assert not report.ok and set(report.different) == {scan, poses}
    assert "beyond" in report.different[poses]


@pytest.mark.slow
def test_compare_regenerated_names_labels_images_and_tampering(tmp_path):
    from creste_lab.data.npz import npz_bytes
    from creste_lab.sim.generate import compare_regenerated

    a, b = _regenerated_pair(tmp_path)
    gt = "sim_gt/0/frames/0.npz"
    with np.load(a / gt) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["lidar_terrain"] = arrays["lidar_terrain"].copy()
    arrays["lidar_terrain"][: arrays["lidar_terrain"].size // 5] += 1  # a fifth of the labels changed
    _rewrite(b, gt, npz_bytes(arrays))
    report = compare_regenerated(a, b)
    assert set(report.different) == {gt} and "lidar_terrain" in report.different[gt]

    a2, b2 = _regenerated_pair(tmp_path / "2")
    (a2 / "timestamps" / "0.txt").write_text("0.0\n")  # edited after the manifest was written
    report = compare_regenerated(a2, b2)
    assert report.different == {"timestamps/0.txt": "changed on disk since the manifest was written"}


@pytest.mark.slow
def test_robot_clearance_keeps_agents_off_the_robot_and_is_recorded(tmp_path):
    from creste_lab.sim.generate import plan_drive, render_sensors
    from creste_lab.sim.scene import DYNAMIC_CLASSES

    spec = GenerateSpec(num_frames=40, num_pedestrians=300, num_cars=0, robot_clearance_m=1.0)
    assert "robot_clearance_m" not in GenerateSpec().to_dict()
    assert spec.to_dict()["robot_clearance_m"] == 1.0
    drive = plan_drive(spec)
    dyn = [int(c) for c in DYNAMIC_CLASSES]
    nearest = {None: np.inf, 1.0: np.inf}
    for k in range(0, 40, 4):
        t, pose = float(drive.timestamps_s[k]), drive.poses_xyyaw[k]
        for clearance in nearest:
            T_wl, lid, _ = render_sensors(drive.world, drive.agents, pose, t, drive.config, spec.seed, k, robot_clearance_m=clearance)
            on_agent = lid.valid & np.isin(lid.terrain, dyn)
            if on_agent.any():
                nearest[clearance] = min(nearest[clearance], float(np.hypot(*lid.sweep[on_agent, :2].T).min()))
    # the LiDAR sits above the robot's centre; agents are burnt into the 0.1 m world raster as whole cells
    # (up to a half-diagonal, 0.07 m, nearer than the box) and ranges are noisy
    assert nearest[1.0] >= 1.0 - 0.15
    assert nearest[None] < 0.5  # without the rule the crowd walks into the robot
    with pytest.raises(ValueError, match="robot_clearance_m"):
        GenerateSpec(robot_clearance_m=-0.5)


def test_randomised_style_changes_the_look_only_and_is_recorded(tmp_path):
    from creste_lab.sim.areas import STYLE_RANGES, get_area, randomised_style
    from creste_lab.sim.generate import spec_area

    styles = [randomised_style(k) for k in range(20)]
    assert styles[3] == randomised_style(3) and len(set(styles)) == 20
    for st in styles:
        for name, (lo, hi) in STYLE_RANGES.items():
            assert lo <= getattr(st, name) <= hi
        assert st.palette_seed >= 10_000 and all(0 <= v <= 255 for v in st.sky_rgb)
    assert spec_area(GenerateSpec()) == get_area("kamppi")
    area = spec_area(GenerateSpec(style_seed=5))
    assert area.style == randomised_style(5) and area.name == "kamppi"
    assert "style_seed" not in GenerateSpec().to_dict()  # manifests without it read as before
    plain = generate_sequence(GenerateSpec(num_frames=1), tmp_path / "a", progress=False)
    styled = generate_sequence(GenerateSpec(num_frames=1, style_seed=5), tmp_path / "b", progress=False)
    assert GenerateSpec(**json.loads(styled.read_text())["spec"]) == GenerateSpec(num_frames=1, style_seed=5)
    ga, gb = load_ground_truth(tmp_path / "a", "0"), load_ground_truth(tmp_path / "b", "0")
    np.testing.assert_array_equal(ga.world.terrain, gb.world.terrain)  # same ground, same operator cost
    np.testing.assert_array_equal(ga.world.cost, gb.world.cost)
    ia = CodaDataset(tmp_path / "a").frame("0", 0).image_rgb.astype(np.int16)
    ib = CodaDataset(tmp_path / "b").frame("0", 0).image_rgb.astype(np.int16)
    assert np.abs(ia - ib).mean() > 5.0  # another light and palette
    assert json.loads(plain.read_text())["files"] != json.loads(styled.read_text())["files"]


def test_camera_height_raises_the_camera_only_and_is_recorded(tmp_path):
    from creste_lab.config import RigConfig
    from creste_lab.geometry import se3_inverse

    assert RigConfig().camera_height_m == pytest.approx(0.6)  # 0.75 m LiDAR, camera 0.15 m below it
    assert RigConfig().with_camera_height(1.5).camera_offset_m == (0.1, 0.0, 0.75)
    with pytest.raises(ValueError, match="height_m"):
        RigConfig().with_camera_height(0.0)
    with pytest.raises(ValueError, match="camera_height_m"):
        GenerateSpec(camera_height_m=-1.0)
    assert "camera_height_m" not in GenerateSpec().to_dict()  # manifests without it read as before
    generate_sequence(GenerateSpec(num_frames=1), tmp_path / "a", progress=False)
    high = generate_sequence(GenerateSpec(num_frames=1, camera_height_m=1.5), tmp_path / "b", progress=False)
    assert GenerateSpec(**json.loads(high.read_text())["spec"]) == GenerateSpec(num_frames=1, camera_height_m=1.5)
    fa, fb = CodaDataset(tmp_path / "a").frame("0", 0), CodaDataset(tmp_path / "b").frame("0", 0)
    # The calibration on disk puts the optical centre 1.5 m above the ground (0.75 m above the LiDAR), same x, y.
    centre_a, centre_b = se3_inverse(fa.calib.T_cam_lidar)[:3, 3], se3_inverse(fb.calib.T_cam_lidar)[:3, 3]
    np.testing.assert_allclose(centre_a, [0.10, 0.0, -0.15], atol=1e-9)
    np.testing.assert_allclose(centre_b, [0.10, 0.0, 0.75], atol=1e-9)
    np.testing.assert_allclose(fa.calib.T_cam_lidar[:3, :3], fb.calib.T_cam_lidar[:3, :3], atol=1e-12)  # same pitch
    np.testing.assert_array_equal(fa.points_lidar, fb.points_lidar)  # the LiDAR and the route did not move
    np.testing.assert_array_equal(fa.T_world_lidar, fb.T_world_lidar)
    # The image is the new camera's: LiDAR returns projected through the new calibration meet its depth.
    gt = load_ground_truth(tmp_path / "b", "0")
    pr = project_lidar_to_image(fb.points_lidar, fb.calib.K, fb.calib.T_cam_lidar, fb.calib.height_px, fb.calib.width_px)
    depth = gt.frame(0)["camera_depth_mm"].astype(np.float64) / 1000.0
    uv = np.floor(pr.uv[pr.kept]).astype(int)
    d = depth[uv[:, 1], uv[:, 0]]
    ok = d > 0
    assert ok.sum() > 300
    assert np.median(np.abs(pr.depth_of_point_m[pr.kept][ok] - d[ok]) / d[ok]) < 0.02
    assert np.abs(fa.image_rgb.astype(np.int16) - fb.image_rgb.astype(np.int16)).mean() > 5.0
