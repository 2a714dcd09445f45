"""Simulator: determinism, road clearance, visit-dependent change, writer, loader round trip."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

from c2f_jax.datasets.kitti import KittiOdometry
from c2f_jax.sim import SimSequence, get_lidar, procedural_route, source
from c2f_jax.sim.lidar import hit_boxes, hit_cylinders, hit_ellipsoids
from c2f_jax.sim.render import moving_vehicles
from c2f_jax.sim.trajectories import (
    Trajectory,
    get_trajectory,
    load_kitti_trajectory,
    poses_from_path,
)
from c2f_jax.sim.world import (
    BOX,
    PARKED,
    F,
    WorldConfig,
    box_footprint,
    build_world,
    present,
)
from c2f_jax.sim.writer import write_sequence

TINY = get_lidar("tiny")


def loop_trajectory(laps: int = 2, radius: float = 60.0, speed: float = 10.0) -> Trajectory:
    """A circle driven ``laps`` times counter-clockwise at 10 Hz."""
    lap = 2 * np.pi * radius / speed
    times = np.arange(int(laps * lap * 10)) / 10.0
    angle = times * speed / radius
    xy = np.stack([radius * np.cos(angle), radius * np.sin(angle)], 1)
    return Trajectory("loop", poses_from_path(xy, angle + np.pi / 2), times)


@pytest.fixture(scope="module")
def loop():
    return loop_trajectory()


def _rows(kind_type, **cols):
    row = np.zeros(F)
    row[0] = kind_type
    for k, v in cols.items():
        row[["type", "cx", "cy", "cz", "ax", "ay", "az", "cos", "sin"].index(k)] = v
    return jnp.asarray(row[None], jnp.float32)


def test_ray_primitive_distances_are_exact():
    rays = jnp.asarray([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], jnp.float32)
    box = _rows(0, cx=10.0, ax=1.0, ay=2.0, az=1.0, cos=1.0)
    cyl = _rows(1, cx=10.0, ax=0.5, az=2.0)
    ell = _rows(2, cx=10.0, ax=2.0, az=1.0)
    np.testing.assert_allclose(np.asarray(hit_boxes(rays, box))[:, 0], [9.0, np.inf], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(hit_cylinders(rays, cyl))[:, 0], [9.5, np.inf], rtol=1e-6)
    np.testing.assert_allclose(
        np.asarray(hit_ellipsoids(rays, ell))[:, 0], [8.0, np.inf], rtol=1e-6
    )
    rotated = _rows(0, cx=10.0, ax=1.0, ay=2.0, az=1.0, cos=0.0, sin=1.0)  # yawed 90 degrees
    np.testing.assert_allclose(np.asarray(hit_boxes(rays, rotated))[0, 0], 8.0, rtol=1e-6)


def test_same_seed_same_bytes_other_seed_differs(loop):
    a = SimSequence(loop, seed=3, sensor=TINY, limit=3)
    source._WORLDS.clear()
    b = SimSequence(loop, seed=3, sensor=TINY, limit=3)
    c = SimSequence(loop, seed=4, sensor=TINY, limit=3)
    assert a.world is not b.world  # built twice
    for i in range(3):
        assert a[i].points.tobytes() == b[i].points.tobytes()
        assert a[i].intensity.tobytes() == b[i].intensity.tobytes()
    assert a[1].points.tobytes() != c[1].points.tobytes()


def test_stride_selects_the_same_scans(loop):
    full = SimSequence(loop, seed=0, sensor=TINY, limit=7)
    strided = SimSequence(loop, seed=0, sensor=TINY, stride=3, limit=3)
    assert strided[2].points.tobytes() == full[6].points.tobytes()
    np.testing.assert_allclose(strided.poses[2], full.poses[6])


@pytest.mark.parametrize("name", ["00", "proc5"])
def test_nothing_stands_on_the_road(name):
    traj = load_kitti_trajectory(name) if name.isdigit() else procedural_route(5, duration_s=120)
    if name.isdigit():
        traj = traj.subsample(1, 1200)
    world = build_world(traj, seed=1)
    assert len(world.prims) > 100
    dense = np.concatenate([traj.xy, (traj.xy[1:] + traj.xy[:-1]) / 2])
    tree = cKDTree(dense)
    for p in world.prims:
        pts = box_footprint(p[1], p[2], p[4], p[5], p[7], p[8], pad=0.0, step=0.25)
        if p[0] != BOX:
            pts = pts[np.hypot(pts[:, 0] - p[1], pts[:, 1] - p[2]) <= p[4] + 1e-6]
            pts = np.concatenate([pts, [p[1:3]]])
        assert tree.query(pts)[0].min() > 3.0, f"primitive {p} is on the road"


def test_traffic_stays_clear_of_the_ego_car(loop):
    world = build_world(loop, seed=2)
    arc = np.arange(len(loop)) * 1.0
    for i in range(0, len(loop), 37):
        cars = moving_vehicles(world, arc[i], loop.times[i], 2)
        centre = (
            np.interp(arc[i], world.path_s, world.path[:, 0]),
            np.interp(arc[i], world.path_s, world.path[:, 1]),
        )
        if len(cars):
            gap = np.hypot(cars[:, 1] - centre[0], cars[:, 2] - centre[1])
            assert gap.min() > 3.0  # another lane (3.5 m) or at least 6 m ahead / behind


def test_revisits_see_different_parked_cars(loop):
    config = WorldConfig(change_period_s=(8.0, 15.0))
    seq = SimSequence(loop, seed=0, sensor=TINY, world_config=config)
    lap = int(round(2 * np.pi * 60.0 / 10.0 * 10))
    i, j = 40, 40 + lap
    assert np.linalg.norm(seq.positions_2d[i] - seq.positions_2d[j]) < 0.5
    slots = seq.world.prims[seq.world.prims[:, 10] == PARKED, 11]
    near = (
        np.hypot(*(seq.world.prims[seq.world.prims[:, 10] == PARKED, 1:3] - seq.world.path[40]).T)
        < 60
    )
    first = present(seq.world.slots, slots[near], seq.timestamps[i], seq.world.seed)
    second = present(seq.world.slots, slots[near], seq.timestamps[j], seq.world.seed)
    assert first.any() and (first != second).any()
    a, b = seq.render(i), seq.render(j)
    assert (a.kind == PARKED).sum() != (b.kind == PARKED).sum()
    static_a, static_b = (a.kind == 2).sum(), (b.kind == 2).sum()
    assert abs(static_a - static_b) < 0.3 * max(static_a, static_b)


def test_sensor_pose_convention(loop):
    seq = SimSequence(loop, seed=0, sensor=TINY, limit=50)
    np.testing.assert_allclose(seq.positions_2d, loop.xy[:50], atol=1e-9)
    np.testing.assert_allclose(seq.poses, seq.camera_poses @ seq.calib_tr, atol=1e-12)
    velo_xy = seq._sim_poses[:, :2, 3]
    ground, _ = seq.world.ground(velo_xy)
    np.testing.assert_allclose(-seq.poses[:, 1, 3] - ground, TINY.height, atol=1e-9)
    scan = seq.render(10)
    ground_z = scan.points[scan.kind == 1, 2]
    assert len(ground_z) > 50 and abs(np.median(ground_z) + TINY.height) < 0.05


def test_procedural_route_revisits_both_ways():
    traj = procedural_route(11, duration_s=400)
    xy, head = traj.xy, traj.heading
    tree = cKDTree(xy)
    same = opposite = 0
    for i, j in tree.query_pairs(5.0):
        if abs(traj.times[i] - traj.times[j]) > 60:
            turn = abs(np.angle(np.exp(1j * (head[i] - head[j]))))
            same += turn < 0.5
            opposite += turn > 2.6
    assert same > 0 and opposite > 0
    rot = traj.poses[:, :3, :3]
    np.testing.assert_allclose(
        rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-9
    )


@pytest.mark.parametrize("name", ["04", "proc3"])
def test_revisit_passes_drive_back_and_again(name):
    base = get_trajectory(name)
    traj = get_trajectory(f"{name}+revisit")
    n = len(base)
    assert traj.name == f"{name}+revisit" and len(traj) == 3 * n
    assert np.all(np.diff(traj.times) > 0)
    np.testing.assert_array_equal(traj.poses[:n], base.poses)
    back = np.linalg.norm(traj.xy[n : 2 * n][::-1] - base.xy, axis=1)
    assert back.min() >= 2.5 - 1e-6 and back.max() <= 3.5 + 1e-6
    turn = np.angle(np.exp(1j * (traj.heading[n : 2 * n][::-1] - base.heading)))
    np.testing.assert_allclose(np.abs(turn), np.pi, atol=1e-6)
    again = np.linalg.norm(traj.xy[2 * n :] - base.xy, axis=1)
    assert again.max() <= 1.5 + 1e-6 and again.max() > 1.0
    np.testing.assert_allclose(traj.heading[2 * n :], base.heading, atol=1e-9)
    right = base.poses[:, [0, 2], 0]  # the way back keeps to the left of the recorded path
    assert np.all(np.sum((traj.xy[n : 2 * n][::-1] - base.xy) * right, axis=1) < 0)


def test_writer_is_atomic_resumable_and_loader_reads_it_back(tmp_path, loop):
    seq = SimSequence(loop, seed=0, sensor=TINY, stride=5, limit=4)
    assert write_sequence(seq, tmp_path, progress=False) == (4, 0)
    velodyne = tmp_path / "sequences" / "loop" / "velodyne"
    original = {p.name: p.read_bytes() for p in velodyne.glob("*.bin")}
    (velodyne / "000003.bin").unlink()
    (velodyne / "000002.bin").unlink()
    (velodyne / ".000002.bin.abc.tmp").write_bytes(original["000002.bin"][:100])  # killed mid-write
    with pytest.raises(ValueError):  # incomplete render: counts disagree, no half scan is read
        KittiOdometry(tmp_path, "loop")
    assert write_sequence(seq, tmp_path, progress=False) == (2, 2)
    assert not list(velodyne.glob(".*"))
    assert {p.name: p.read_bytes() for p in velodyne.glob("*.bin")} == original
    kitti = KittiOdometry(tmp_path, "loop")
    assert len(kitti) == 4
    np.testing.assert_allclose(kitti.poses, seq.poses, atol=1e-12)
    np.testing.assert_allclose(kitti.positions_2d, seq.positions_2d, atol=1e-12)
    np.testing.assert_array_equal(kitti[2].points, seq[2].points)
    np.testing.assert_allclose(kitti.timestamps, seq.timestamps)


def test_disk_cache_returns_the_rendered_scan(tmp_path, loop):
    seq = SimSequence(loop, seed=0, sensor=TINY, limit=3, cache=tmp_path)
    first = seq[1]
    assert (tmp_path / "sequences" / "loop" / "velodyne" / "000001.bin").is_file()
    again = SimSequence(loop, seed=0, sensor=TINY, limit=3, cache=tmp_path)[1]
    np.testing.assert_array_equal(first.points, again.points)
    assert dataclasses.asdict(first)["source"] == again.source


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(FileNotFoundError, match="08"):
        load_kitti_trajectory("08")
    with pytest.raises(ValueError, match="sensor"):
        SimSequence("04", sensor="nope")
    with pytest.raises(ValueError, match="stride"):
        SimSequence("04", stride=0)
    with pytest.raises(IndexError):
        SimSequence("04", sensor=TINY, limit=2)[5]


def test_registry_builds_a_sequence(loop):
    from c2f_jax.datasets import SequenceLike, load

    seq = load("sim", trajectory=loop, seed=0, sensor=TINY, limit=2)
    assert isinstance(seq, SequenceLike) and len(seq) == 2
    scan = seq[1]
    assert scan.points.dtype == np.float32 and scan.points.shape[1] == 3 and len(scan.points) > 100
    np.testing.assert_allclose(scan.pose, seq.poses[1])


def test_cli_renders_kitti_layout(tmp_path, capsys):
    from c2f_jax.sim.__main__ import main

    argv = ["--trajectory", "04", "--out", str(tmp_path), "--sensor", "tiny", "--limit", "3"]
    assert main([*argv, "--stride", "2", "--quiet"]) == 0
    assert "3 scans rendered" in capsys.readouterr().out
    kitti = KittiOdometry(tmp_path, "04")
    assert len(kitti) == 3
    original = load_kitti_trajectory("04").poses[[0, 2, 4]]
    np.testing.assert_allclose(kitti.positions_2d, original[:, [0, 2], 3], atol=1e-9)
    assert (tmp_path / "poses_original" / "04.txt").is_file()
    assert main([*argv, "--stride", "2", "--quiet"]) == 0
    assert "0 scans rendered, 3 already there" in capsys.readouterr().out


def test_culling_drops_no_hit():
    """Sector x beam-group culling gives the same scan as casting every ray at everything."""
    street = load_kitti_trajectory("00").subsample(1, 400)
    brute = dataclasses.replace(TINY, sectors=1, group_edges_deg=(), name="brute")
    fine = dataclasses.replace(TINY, columns=256, sectors=32, name="fine")
    brute = dataclasses.replace(brute, columns=256)
    culled = SimSequence(street, seed=5, sensor=fine)
    full = SimSequence(street, seed=5, sensor=brute)
    for i in (0, 333):
        a, b = culled.render(i), full.render(i)
        assert (a.kind == 2).sum() > 100 and (a.kind == PARKED).sum() > 10
        np.testing.assert_array_equal(a.ray, b.ray)
        np.testing.assert_array_equal(a.kind, b.kind)
        np.testing.assert_allclose(a.points, b.points, atol=1e-5)


def test_default_cache_folder_is_keyed_by_renderer_version_and_configs(monkeypatch, tmp_path, loop):
    monkeypatch.setenv("C2F_CACHE", str(tmp_path))
    base = SimSequence(loop, seed=0, sensor=TINY, limit=2, cache=True).cache_root
    assert base.parent == tmp_path / "sim" and f"-v{source.RENDER_VERSION}-" in base.name
    other_world = SimSequence(
        loop, seed=0, sensor=TINY, limit=2, cache=True, world_config=WorldConfig(clearance=5.0)
    )
    assert other_world.cache_root != base
    monkeypatch.setattr(source, "RENDER_VERSION", source.RENDER_VERSION + 1)
    assert SimSequence(loop, seed=0, sensor=TINY, limit=2, cache=True).cache_root != base


def test_prerender_fills_the_cache_with_the_scans_the_sequence_renders(tmp_path):
    from c2f_jax.sim.prerender import missing_scans, prerender

    seq = SimSequence("04", seed=5, sensor="tiny", limit=7, cache=tmp_path)
    seq[2]  # one scan already cached
    assert missing_scans(seq) == [0, 1, 3, 4, 5, 6]
    assert prerender("04", 5, "tiny", limit=7, cache=tmp_path, workers=4) == 0  # too few
    done = prerender("04", 5, "tiny", limit=7, cache=tmp_path, workers=2, min_scans=2)
    assert done == 6 and missing_scans(seq) == []
    fresh = SimSequence("04", seed=5, sensor="tiny", limit=7)
    for i in (0, 5):
        np.testing.assert_array_equal(seq[i].points, fresh.render(i).points)
    assert prerender("04", 5, "tiny", limit=7, cache=False, workers=1) == 0  # one process
    with pytest.raises(ValueError, match="needs a disk cache"):
        prerender("04", 5, "tiny", limit=7, cache=False, workers=2)


def test_prerender_of_an_evaluation_renders_what_it_will_read(tmp_path):
    from c2f_jax.evaluation import EvalConfig, load_sequence, prerender_sim
    from c2f_jax.sim.prerender import missing_scans

    config = EvalConfig(dataset="sim", sequence="04", stride=40, root=str(tmp_path))
    assert prerender_sim(config, workers=2) == 0  # 7 scans: fewer than 100 a process
    assert prerender_sim(dataclasses.replace(config, dataset="kitti"), workers=2) == 0
    assert len(missing_scans(load_sequence(config))) == 7
    assert prerender_sim(config, workers=2, min_scans=3) == 7
    assert missing_scans(load_sequence(config)) == []
