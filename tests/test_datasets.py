"""Dataset loaders on tiny fixtures written by hand in the exact on-disk formats."""

from __future__ import annotations

import warnings
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from c2f_jax import datasets
from c2f_jax.datasets import DatasetError, DatasetNotFoundError, DatasetWarning, Scan, SequenceLike
from c2f_jax.datasets import io as dio
from c2f_jax.datasets.folder import FolderSequence
from c2f_jax.datasets.kitti import KittiOdometry, write_kitti_metadata
from c2f_jax.datasets.kitti360 import Kitti360
from c2f_jax.datasets.pointfiles import read_scan

SHARED_KITTI = Path("/work/shared/kitti")
README_COUNTS = {
    "00": 4541, "01": 1101, "02": 4661, "03": 801, "04": 271,
    "05": 2761, "06": 1101, "07": 1101, "09": 1591, "10": 1201,
}  # fmt: skip
needs_shared = pytest.mark.skipif(not SHARED_KITTI.is_dir(), reason="shared KITTI poses absent")


# --- fixture writers (plain text / bytes, independent of the package's writers) ----------------


def rigid(rng: np.random.Generator, scale: float = 10.0) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = q, rng.normal(size=3) * scale
    return out


def kitti_row(pose: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in pose[:3].ravel())


def cloud(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(-20, 20, size=(n, 4)).astype(np.float32)


def write_bin(path: Path, data: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    data.astype("<f4").tofile(path)


def make_kitti(root: Path, seq: str = "00", n: int = 4, *, semantic: bool = False, seed: int = 0):
    rng = np.random.default_rng(seed)
    seq_dir = root / "sequences" / seq
    scans = [cloud(rng, 10 + i) for i in range(n)]
    for i, scan in enumerate(scans):
        write_bin(seq_dir / "velodyne" / f"{i:06d}.bin", scan)
    tr = rigid(rng, 0.3)
    p = " ".join(["7.0e+02"] + ["0.0e+00"] * 11)
    (seq_dir / "calib.txt").write_text(f"P0: {p}\nP1: {p}\nP2: {p}\nP3: {p}\nTr: {kitti_row(tr)}\n")
    (seq_dir / "times.txt").write_text("".join(f"{0.1037 * i:e}\n" for i in range(n)))
    cam = np.stack([rigid(rng) for _ in range(n)])
    pose_file = seq_dir / "poses.txt" if semantic else root / "poses" / f"{seq}.txt"
    pose_file.parent.mkdir(parents=True, exist_ok=True)
    pose_file.write_text("".join(kitti_row(c) + "\n" for c in cam))
    return scans, cam, tr, pose_file


def caught(fn, *args, **kwargs):
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        out = fn(*args, **kwargs)
    return out, [str(w.message) for w in record]


# --- KITTI odometry ----------------------------------------------------------------------------


@pytest.mark.parametrize("semantic", [False, True])
def test_kitti_reads_scans_poses_times(tmp_path, semantic):
    scans, cam, tr, _ = make_kitti(tmp_path, "03", semantic=semantic)
    seq = KittiOdometry(tmp_path, 3)
    assert isinstance(seq, SequenceLike) and seq.name == "kitti-03" and len(seq) == 4
    np.testing.assert_allclose(seq.poses, cam @ tr, rtol=0, atol=1e-9)
    rows = np.array([[float(v) for v in kitti_row(c).split()] for c in cam])
    np.testing.assert_array_equal(seq.positions_2d, rows[:, [3, 11]])
    np.testing.assert_allclose(seq.timestamps, 0.1037 * np.arange(4))
    scan = seq[2]
    assert isinstance(scan, Scan) and scan.index == 2 and scan.source.endswith("000002.bin")
    np.testing.assert_array_equal(scan.points, scans[2][:, :3])
    np.testing.assert_array_equal(scan.intensity, scans[2][:, 3])
    assert scan.points.dtype == np.float32 and scan.pose.dtype == np.float64
    np.testing.assert_array_equal(scan.pose, seq.poses[2])
    assert seq[-1].index == 3 and [s.index for s in seq] == [0, 1, 2, 3]
    with pytest.raises(IndexError):
        seq[4]


def test_kitti_lidar_pose_moves_points_like_the_camera_chain(tmp_path):
    _, cam, tr, _ = make_kitti(tmp_path)
    seq = KittiOdometry(tmp_path, "00")
    p_velo = np.array([3.0, -1.0, 0.5, 1.0])
    for i in range(len(seq)):
        np.testing.assert_allclose(seq.poses[i] @ p_velo, cam[i] @ (tr @ p_velo), atol=1e-9)


@needs_shared
def test_shared_kitti_trajectories_load_poses_only():
    for seq, count in README_COUNTS.items():
        traj, messages = caught(
            KittiOdometry, SHARED_KITTI, seq, poses_only=True, nominal_calib=True
        )
        assert len(traj) == count and traj.poses.shape == (count, 4, 4)
        assert traj.positions_2d.shape == (count, 2) and traj.timestamps.shape == (count,)
        assert any("nominal" in m for m in messages)
    with pytest.raises(DatasetError, match="poses-only"):
        traj[0]
    with pytest.raises(DatasetNotFoundError, match=r"unknown KITTI sequence '08'.*'07', '09'"):
        KittiOdometry(SHARED_KITTI, 8, poses_only=True, nominal_calib=True)


@needs_shared
def test_shared_kitti_00_has_944_revisits():
    traj, _ = caught(KittiOdometry, SHARED_KITTI, "00", poses_only=True, nominal_calib=True)
    xy = traj.positions_2d
    revisit = np.zeros(len(xy), bool)
    for start in range(0, len(xy), 512):
        rows = np.arange(start, min(start + 512, len(xy)))
        dist = np.linalg.norm(xy[rows, None] - xy[None], axis=-1)
        earlier = np.arange(len(xy))[None] < rows[:, None] - 50
        revisit[rows] = ((dist <= 10.0) & earlier).any(axis=1)
    assert revisit.sum() == 944


@needs_shared
def test_poses_only_without_nominal_flag_needs_calib():
    with pytest.raises(DatasetNotFoundError, match=r"calib\.txt.*nominal_calib"):
        KittiOdometry(SHARED_KITTI, "00", poses_only=True)


def test_kitti_missing_calib(tmp_path):
    make_kitti(tmp_path)
    (tmp_path / "sequences/00/calib.txt").unlink()
    with pytest.raises(DatasetNotFoundError, match=r"calib\.txt: calib file missing"):
        KittiOdometry(tmp_path, "00")
    seq, messages = caught(KittiOdometry, tmp_path, "00", nominal_calib=True)
    np.testing.assert_array_equal(seq.velo_to_cam, dio.NOMINAL_KITTI_TR)
    assert any("nominal" in m for m in messages)


def test_kitti_bad_roots_and_sequences(tmp_path):
    with pytest.raises(DatasetNotFoundError, match="does not exist"):
        KittiOdometry(tmp_path / "nowhere", "00")
    make_kitti(tmp_path, "00")
    with pytest.raises(
        DatasetNotFoundError, match=r"unknown KITTI sequence '07'.*available: \['00'\]"
    ):
        KittiOdometry(tmp_path, 7)


def test_kitti_pose_count_mismatch(tmp_path):
    _, _, _, pose_file = make_kitti(tmp_path)
    lines = pose_file.read_text().splitlines()
    pose_file.write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(DatasetError, match=rf"{pose_file}: 3 poses for 4 scans"):
        KittiOdometry(tmp_path, "00")


def test_kitti_times_count_mismatch_and_missing_poses(tmp_path):
    _, _, _, pose_file = make_kitti(tmp_path)
    times = tmp_path / "sequences/00/times.txt"
    times.write_text("0.0\n0.1\n")
    with pytest.raises(DatasetError, match=rf"{times}: 2 timestamps for 4 scans"):
        KittiOdometry(tmp_path, "00")
    times.unlink()
    pose_file.unlink()
    seq, messages = caught(KittiOdometry, tmp_path, "00")
    assert seq.poses is None and seq.positions_2d is None and seq[0].pose is None
    assert any("no ground-truth poses" in m for m in messages)
    assert any("assuming 10 Hz" in m for m in messages)
    np.testing.assert_allclose(seq.timestamps, [0.0, 0.1, 0.2, 0.3])


def test_kitti_pose_wrong_columns(tmp_path):
    _, _, _, pose_file = make_kitti(tmp_path)
    lines = pose_file.read_text().splitlines()
    lines[2] += " 1.0"
    pose_file.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=rf"{pose_file}: line 3 has 13 columns, expected 12"):
        KittiOdometry(tmp_path, "00")


def test_bin_size_not_multiple_of_16(tmp_path):
    make_kitti(tmp_path)
    bad = tmp_path / "sequences/00/velodyne/000001.bin"
    bad.write_bytes(bad.read_bytes()[:-6])
    seq = KittiOdometry(tmp_path, "00")
    with pytest.raises(DatasetError, match=rf"{bad}: size \d+ bytes is not a multiple of 16"):
        seq[1]


def test_nonfinite_points_dropped_with_count(tmp_path):
    scans, *_ = make_kitti(tmp_path)
    data = scans[0].copy()
    data[[1, 4], 0], data[7, 2] = np.nan, np.inf
    path = tmp_path / "sequences/00/velodyne/000000.bin"
    write_bin(path, data)
    scan, messages = caught(KittiOdometry(tmp_path, "00").__getitem__, 0)
    keep = np.ones(len(data), bool)
    keep[[1, 4, 7]] = False
    np.testing.assert_array_equal(scan.points, data[keep, :3])
    np.testing.assert_array_equal(scan.intensity, data[keep, 3])
    assert any(str(path) in m and "dropped 3 of 10 points" in m for m in messages)


def test_empty_scan_is_valid_and_flagged(tmp_path):
    make_kitti(tmp_path)
    path = tmp_path / "sequences/00/velodyne/000003.bin"
    path.write_bytes(b"")
    scan, messages = caught(KittiOdometry(tmp_path, "00").__getitem__, 3)
    assert scan.points.shape == (0, 3) and scan.intensity.shape == (0,) and scan.num_points == 0
    assert scan.pose.shape == (4, 4)
    assert any(str(path) in m and "empty" in m for m in messages)


# --- KITTI-360 ---------------------------------------------------------------------------------


def make_kitti360(root: Path, frames_with_pose=(0, 1, 3), n: int = 5, seed: int = 1):
    rng = np.random.default_rng(seed)
    drive = "2013_05_28_drive_0002_sync"
    velo = root / "data_3d_raw" / drive / "velodyne_points"
    scans = [cloud(rng, 6) for _ in range(n)]
    for i, scan in enumerate(scans):
        write_bin(velo / "data" / f"{i:010d}.bin", scan)
    (velo / "timestamps.txt").write_text(
        "".join(f"2013-05-28 08:46:{2 + i:02d}.{100000000 * i + 780153:09d}\n" for i in range(n))
    )
    calib = root / "calibration"
    calib.mkdir(parents=True)
    cam_to_pose = {f"image_0{k}": rigid(rng, 1.0) for k in range(4)}
    (calib / "calib_cam_to_pose.txt").write_text(
        "".join(f"{k}: {kitti_row(v)}\n" for k, v in cam_to_pose.items())
    )
    cam0_to_velo = rigid(rng, 1.0)
    (calib / "calib_cam_to_velo.txt").write_text(kitti_row(cam0_to_velo) + "\n")
    world_pose = {f: rigid(rng, 100.0) for f in frames_with_pose}
    poses_dir = root / "data_poses" / drive
    poses_dir.mkdir(parents=True)
    (poses_dir / "poses.txt").write_text(
        "".join(f"{f} {kitti_row(p)}\n" for f, p in world_pose.items())
    )
    return drive, scans, world_pose, cam_to_pose["image_00"], cam0_to_velo


def test_kitti360_sparse_poses_and_calibration_chain(tmp_path):
    drive, scans, world_pose, pose_cam0, velo_cam0 = make_kitti360(tmp_path)
    seq, messages = caught(datasets.load, "kitti360", root=tmp_path, sequence=2)
    assert any("2 of 5 scans have no pose" in m for m in messages)
    assert len(seq) == 3 and seq.frames.tolist() == [0, 1, 3] and seq.name == f"kitti360-{drive}"
    p_velo = np.array([1.5, -2.0, 0.3, 1.0])
    for i, frame in enumerate([0, 1, 3]):
        p_cam0 = np.linalg.solve(velo_cam0, p_velo)  # calib_cam_to_velo maps cam0 -> velo
        expected = world_pose[frame] @ (pose_cam0 @ p_cam0)
        np.testing.assert_allclose(seq.poses[i] @ p_velo, expected, atol=1e-8)
    np.testing.assert_allclose(seq.positions_2d, seq.poses[:, :2, 3])
    scan = seq[2]
    assert scan.index == 2 and scan.source.endswith("0000000003.bin")
    np.testing.assert_array_equal(scan.points, scans[3][:, :3])
    base = datetime(2013, 5, 28, 8, 46, 2, tzinfo=UTC).timestamp()
    np.testing.assert_allclose(
        seq.timestamps - base, [0.000780153, 1.100780153, 3.300780153], atol=1e-5
    )


def test_kitti360_errors(tmp_path):
    with pytest.raises(DatasetNotFoundError, match="does not exist"):
        Kitti360(tmp_path / "nowhere", 0)
    make_kitti360(tmp_path)
    with pytest.raises(
        DatasetNotFoundError, match=r"unknown KITTI-360 drive.*0009.*drive_0002_sync"
    ):
        Kitti360(tmp_path, 9)
    poses = tmp_path / "data_poses/2013_05_28_drive_0002_sync/poses.txt"
    poses.rename(poses.with_suffix(".bak"))
    with pytest.raises(DatasetNotFoundError, match=rf"{poses}: KITTI-360 poses file not found"):
        Kitti360(tmp_path, 2)
    poses.with_suffix(".bak").rename(poses)
    velo = tmp_path / "calibration/calib_cam_to_velo.txt"
    velo.write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match=rf"{velo}: 11 numbers, expected 12"):
        Kitti360(tmp_path, 2)
    velo.unlink()
    with pytest.raises(DatasetNotFoundError, match=rf"{velo}: .*not found"):
        Kitti360(tmp_path, 2)


# --- generic folder ----------------------------------------------------------------------------


def lzf_compress(raw: bytes) -> bytes:
    """A small greedy LZF encoder (literal runs + back references), to feed the reader."""
    out, literal, seen, i = bytearray(), bytearray(), {}, 0

    def flush():
        for k in range(0, len(literal), 32):
            chunk = literal[k : k + 32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
        literal.clear()

    while i < len(raw):
        j = seen.get(raw[i : i + 3]) if i + 3 <= len(raw) else None
        if i + 3 <= len(raw):
            seen[raw[i : i + 3]] = i
        if j is not None and 0 < i - j <= 8192:
            length = 3
            while i + length < len(raw) and length < 264 and raw[j + length] == raw[i + length]:
                length += 1
            flush()
            back, stored = i - j - 1, length - 2
            if stored < 7:
                out.append((stored << 5) | (back >> 8))
            else:
                out.extend([(7 << 5) | (back >> 8), stored - 7])
            out.append(back & 0xFF)
            i += length
        else:
            literal.append(raw[i])
            i += 1
    flush()
    return bytes(out)


def pcd_bytes(data: np.ndarray, mode: str) -> bytes:
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\n"
        f"SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {len(data)}\nHEIGHT 1\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(data)}\nDATA {mode}\n"
    ).encode()
    if mode == "binary":
        return header + data.astype("<f4").tobytes()
    if mode == "binary_compressed":
        raw = np.ascontiguousarray(data.astype("<f4").T).tobytes()
        packed = lzf_compress(raw)
        return header + np.array([len(packed), len(raw)], "<u4").tobytes() + packed
    return header + "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in data).encode()


def ply_bytes(data: np.ndarray, fmt: str) -> bytes:
    header = (
        f"ply\nformat {fmt} 1.0\ncomment tiny\nelement vertex {len(data)}\nproperty float x\n"
        "property float y\nproperty float z\nproperty float intensity\nelement face 0\n"
        "property list uchar int vertex_indices\nend_header\n"
    ).encode()
    if fmt.startswith("binary"):
        return header + data.astype("<f4" if "little" in fmt else ">f4").tobytes()
    return header + "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in data).encode()


@pytest.mark.parametrize(
    ("name", "writer"),
    [
        ("a.bin", lambda p, d: write_bin(p, d)),
        ("a.npy", lambda p, d: np.save(p, d)),
        ("a.pcd", lambda p, d: p.write_bytes(pcd_bytes(d, "ascii"))),
        ("b.pcd", lambda p, d: p.write_bytes(pcd_bytes(d, "binary"))),
        ("c.pcd", lambda p, d: p.write_bytes(pcd_bytes(d, "binary_compressed"))),
        ("a.ply", lambda p, d: p.write_bytes(ply_bytes(d, "ascii"))),
        ("b.ply", lambda p, d: p.write_bytes(ply_bytes(d, "binary_little_endian"))),
        ("c.ply", lambda p, d: p.write_bytes(ply_bytes(d, "binary_big_endian"))),
    ],
)
def test_point_file_formats(tmp_path, name, writer):
    data = cloud(np.random.default_rng(2), 7)
    writer(tmp_path / name, data)
    points, intensity = read_scan(tmp_path / name)
    np.testing.assert_array_equal(points, data[:, :3])
    np.testing.assert_array_equal(intensity, data[:, 3])


def test_lzf_back_references_and_overlapping_copies():
    from c2f_jax.datasets.pointfiles import lzf_decompress

    # literal "abc", then 6 bytes from 3 back (overlapping copy), then 9 (long form) from 9 back
    stream = bytes([2, *b"abc", 4 << 5, 2, 7 << 5, 0, 8])
    assert lzf_decompress(stream, 18) == b"abc" * 6
    with pytest.raises(DatasetError, match="corrupt LZF data"):
        lzf_decompress(bytes([1 << 5, 5]), 3)
    with pytest.raises(DatasetError, match="unpacks to 3 bytes, expected 4"):
        lzf_decompress(bytes([2, *b"abc"]), 4)


def test_binary_compressed_pcd_of_a_real_sized_scan(tmp_path):
    rng = np.random.default_rng(5)
    data = cloud(rng, 2000)
    data[:, 3] = np.round(data[:, 3], 1)  # repeated values: the encoder emits back references
    (tmp_path / "s.pcd").write_bytes(pcd_bytes(data, "binary_compressed"))
    points, intensity = read_scan(tmp_path / "s.pcd")
    np.testing.assert_array_equal(points, data[:, :3].astype(np.float32))
    np.testing.assert_array_equal(intensity, data[:, 3].astype(np.float32))


def test_npy_xyz_only_and_bad_shape(tmp_path):
    data = cloud(np.random.default_rng(3), 5)[:, :3]
    np.save(tmp_path / "a.npy", data)
    points, intensity = read_scan(tmp_path / "a.npy")
    np.testing.assert_array_equal(points, data)
    assert intensity is None
    np.save(tmp_path / "b.npy", np.zeros((5, 2)))
    with pytest.raises(DatasetError, match=r"b\.npy: array of shape \(5, 2\)"):
        read_scan(tmp_path / "b.npy")
    (tmp_path / "c.pcd").write_bytes(pcd_bytes(np.zeros((3, 4)), "binary")[:-8])
    with pytest.raises(DatasetError, match=r"c\.pcd: binary PCD data holds 40 bytes"):
        read_scan(tmp_path / "c.pcd")
    (tmp_path / "d.pcd").write_bytes(pcd_bytes(np.zeros((3, 4)), "binary_lzma"))
    with pytest.raises(DatasetError, match=r"d\.pcd: PCD 'DATA binary_lzma' is not supported"):
        read_scan(tmp_path / "d.pcd")
    (tmp_path / "g.pcd").write_bytes(pcd_bytes(np.zeros((3, 4)), "binary_compressed")[:-2])
    with pytest.raises(DatasetError, match=r"g\.pcd: binary_compressed PCD is truncated"):
        read_scan(tmp_path / "g.pcd")
    short = ply_bytes(np.zeros((3, 4)), "ascii").splitlines(keepends=True)[:-1]
    (tmp_path / "e.ply").write_bytes(b"".join(short))
    with pytest.raises(DatasetError, match=r"e\.ply: header announces 3 points, data has 2 lines"):
        read_scan(tmp_path / "e.ply")
    (tmp_path / "f.xyz").write_text("1 2 3\n")
    with pytest.raises(DatasetError, match=r"f\.xyz: unknown scan format '\.xyz'"):
        read_scan(tmp_path / "f.xyz")


def make_folder(root: Path, n: int = 3, seed: int = 4):
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    scans = [cloud(rng, 5 + i) for i in range(n)]
    for i, scan in enumerate(scans):
        # names sort naturally: scan_2 before scan_10
        (root / f"scan_{2 + 8 * i}.pcd").write_bytes(
            pcd_bytes(scan, "binary" if i % 2 else "ascii")
        )
    poses = np.stack([rigid(rng) for _ in range(n)])
    return scans, poses


def test_folder_with_kitti_poses_and_times(tmp_path):
    scans, poses = make_folder(tmp_path / "run")
    (tmp_path / "run/poses.txt").write_text("".join(kitti_row(p) + "\n" for p in poses))
    (tmp_path / "run/times.txt").write_text("0.5\n0.75\n1.0\n")
    seq = datasets.load("folder", root=tmp_path / "run")
    assert len(seq) == 3 and seq.name == "run"
    np.testing.assert_allclose(seq.poses, poses, atol=1e-11)
    np.testing.assert_allclose(seq.positions_2d, poses[:, :2, 3], atol=1e-11)
    np.testing.assert_array_equal(seq.timestamps, [0.5, 0.75, 1.0])
    for i in range(3):
        np.testing.assert_array_equal(seq[i].points, scans[i][:, :3])
    extr = rigid(np.random.default_rng(9), 1.0)
    moved = FolderSequence(tmp_path, "run", extrinsic=extr)
    np.testing.assert_allclose(moved.poses, poses @ extr, atol=1e-9)
    with pytest.raises(DatasetNotFoundError, match=r"unknown sequence 'walk'.*\['run'\]"):
        FolderSequence(tmp_path, "walk")


def test_folder_with_tum_poses(tmp_path):
    scans, poses = make_folder(tmp_path / "run")
    quat = dio.matrix_to_quat(poses[:, :3, :3])
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    lines += [
        f"{10 + i} " + " ".join(repr(float(v)) for v in (*poses[i, :3, 3], *quat[i]))
        for i in range(3)
    ]
    (tmp_path / "traj.tum").write_text("\n".join(lines) + "\n")
    seq = FolderSequence(tmp_path / "run", poses=tmp_path / "traj.tum")
    np.testing.assert_allclose(seq.poses, poses, atol=1e-9)
    np.testing.assert_array_equal(seq.timestamps, [10.0, 11.0, 12.0])


def test_folder_bad_pose_files(tmp_path):
    make_folder(tmp_path / "run")
    bad = tmp_path / "bad.txt"
    bad.write_text("0 1 2 3 0 0 0 1\n1 1 2 3 0 0 1\n")
    with pytest.raises(DatasetError, match=rf"{bad}: line 2 has 7 columns, expected 12 or 8"):
        FolderSequence(tmp_path / "run", poses=bad)
    bad.write_text("0 1 2 3 0 0 0 1\n" + " ".join(["1"] * 12) + "\n")
    with pytest.raises(DatasetError, match=rf"{bad}: line 2 has 12 columns, but line 1 has 8"):
        FolderSequence(tmp_path / "run", poses=bad)
    bad.write_text("0 1 2 3 0 0 0 1\n1 nan 2 3 0 0 0 1\n2 1 2 x 0 0 0 1\n")
    with pytest.raises(DatasetError, match=rf"{bad}: line 3 is not all numbers"):
        FolderSequence(tmp_path / "run", poses=bad)
    bad.write_text("0 1 2 3 0 0 0 1\n1 nan 2 3 0 0 0 1\n2 1 2 3 0 0 0 1\n")
    with pytest.raises(DatasetError, match=rf"{bad}: line 2 has NaN/inf values"):
        FolderSequence(tmp_path / "run", poses=bad)
    bad.write_text("1 2 3 4 5\n")
    with pytest.raises(DatasetError, match=rf"{bad}: line 1 has 5 columns"):
        FolderSequence(tmp_path / "run", poses=bad)
    bad.write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match=rf"{bad}: 2 poses for 3 scans"):
        FolderSequence(tmp_path / "run", poses=bad)
    with pytest.raises(DatasetNotFoundError, match="poses file not found"):
        FolderSequence(tmp_path / "run", poses=tmp_path / "missing.txt")
    with pytest.raises(DatasetNotFoundError, match="no scan files"):
        FolderSequence(tmp_path)


# --- io round trips and laws -------------------------------------------------------------------


quats = arrays(np.float64, (5, 4), elements=st.floats(-1, 1)).filter(
    lambda q: bool(np.all(np.linalg.norm(q, axis=1) > 0.1))
)
translations = arrays(np.float64, (5, 3), elements=st.floats(-1e4, 1e4))


def poses_from(quat: np.ndarray, trans: np.ndarray) -> np.ndarray:
    poses = np.tile(np.eye(4), (len(quat), 1, 1))
    poses[:, :3, :3], poses[:, :3, 3] = dio.quat_to_matrix(quat), trans
    return poses


@settings(max_examples=30, deadline=None)
@given(quats, translations)
def test_kitti_poses_round_trip_exactly(tmp_path_factory, quat, trans):
    path = tmp_path_factory.mktemp("rt") / "poses.txt"
    poses = poses_from(quat, trans)
    dio.write_kitti_poses(path, poses)
    np.testing.assert_array_equal(dio.read_kitti_poses(path), poses)
    assert dio.read_poses(path).format == "kitti"


@settings(max_examples=30, deadline=None)
@given(quats, translations)
def test_tum_quaternions_are_rotations_matching_kitti_rows(tmp_path_factory, quat, trans):
    rot = dio.quat_to_matrix(quat)
    np.testing.assert_allclose(
        rot @ np.swapaxes(rot, 1, 2), np.tile(np.eye(3), (5, 1, 1)), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    folder = tmp_path_factory.mktemp("tum")
    poses = poses_from(quat, trans)
    rows = np.concatenate([np.arange(5.0)[:, None], trans, quat], axis=1)
    (folder / "traj.txt").write_text("".join(" ".join(map(repr, r.tolist())) + "\n" for r in rows))
    dio.write_kitti_poses(folder / "kitti.txt", poses)
    tum = dio.read_poses(folder / "traj.txt")
    assert tum.format == "tum"
    np.testing.assert_allclose(tum.poses, dio.read_poses(folder / "kitti.txt").poses, atol=1e-9)
    back = dio.matrix_to_quat(rot)
    unit = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    np.testing.assert_allclose(np.abs(np.sum(back * unit, axis=1)), 1.0, atol=1e-9)


def test_write_kitti_bin_atomic_round_trip(tmp_path):
    data = cloud(np.random.default_rng(5), 11)
    path = dio.write_kitti_bin(tmp_path / "sub" / "000000.bin", data[:, :3], data[:, 3])
    assert path.stat().st_size == 11 * 16 and [p.name for p in path.parent.iterdir()] == [
        "000000.bin"
    ]
    np.testing.assert_array_equal(dio.read_kitti_bin(path), data)
    dio.write_kitti_bin(path, data[:3, :3])
    np.testing.assert_array_equal(dio.read_kitti_bin(path)[:, 3], 0.0)


def test_atomic_write_keeps_old_file_on_failure(tmp_path, monkeypatch):
    path = dio.atomic_write_text(tmp_path / "t.txt", "old\n")

    def boom(*_):
        raise OSError("disk full")

    monkeypatch.setattr(dio.os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        dio.write_times(path, [1.0])
    assert path.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["t.txt"]


def test_calib_and_times_writers_round_trip(tmp_path):
    rng = np.random.default_rng(6)
    tr, p0 = rigid(rng), rng.normal(size=(3, 4))
    path = dio.write_kitti_calib(tmp_path / "calib.txt", {"P0": p0, "Tr": tr})
    assert path.read_text().splitlines()[1].startswith("Tr: ")
    calib = dio.read_kitti_calib(path)
    np.testing.assert_array_equal(calib["P0"], p0.ravel())
    np.testing.assert_array_equal(dio.kitti_velo_to_cam(calib, path), tr)
    times = np.cumsum(rng.uniform(0.09, 0.11, size=20))
    np.testing.assert_array_equal(
        dio.read_times(dio.write_times(tmp_path / "times.txt", times)), times
    )
    (tmp_path / "bad.txt").write_text("P0: 1 2 3\nno colon here\n")
    with pytest.raises(DatasetError, match=r"bad\.txt: line 2 is not 'KEY: numbers'"):
        dio.read_kitti_calib(tmp_path / "bad.txt")


def test_simulator_layout_written_with_io_reads_back(tmp_path):
    rng = np.random.default_rng(7)
    scans = [cloud(rng, 8) for _ in range(3)]
    lidar, tr = np.stack([rigid(rng) for _ in range(3)]), rigid(rng, 0.3)
    layout = write_kitti_metadata(tmp_path, 5, lidar @ np.linalg.inv(tr), [0.0, 0.1, 0.2], tr)
    for i, scan in enumerate(scans):
        dio.write_kitti_bin(layout.scan(i), scan)
    assert layout.scan(2) == tmp_path / "sequences/05/velodyne/000002.bin"
    assert sorted(dio.read_kitti_calib(layout.calib)) == ["P0", "P1", "P2", "P3", "Tr"]
    seq = KittiOdometry(tmp_path, "05")
    np.testing.assert_allclose(seq.poses, lidar, atol=1e-9)
    np.testing.assert_array_equal(seq.velo_to_cam, tr)
    np.testing.assert_array_equal(seq[1].points, scans[1][:, :3])


# --- registry ----------------------------------------------------------------------------------


def test_registry_names_and_errors(tmp_path, monkeypatch):
    assert datasets.available() == ["folder", "kitti", "kitti360", "sim"]
    assert datasets.resolve("kitti") is KittiOdometry and datasets.resolve("kitti360") is Kitti360
    with pytest.raises(ValueError, match=r"unknown dataset 'nope'; available: \['folder'"):
        datasets.load("nope")
    monkeypatch.setitem(datasets.REGISTRY, "ghost", "c2f_jax.no_such_module:Thing")
    with pytest.raises(datasets.DatasetUnavailableError, match="c2f_jax.no_such_module"):
        datasets.load("ghost")
    monkeypatch.setitem(datasets.REGISTRY, "ghost", "c2f_jax.datasets.io:NoSuchThing")
    with pytest.raises(datasets.DatasetUnavailableError, match="defines no 'NoSuchThing'"):
        datasets.load("ghost")


def test_registry_sim_entry():
    try:
        factory = datasets.resolve("sim")
    except datasets.DatasetUnavailableError as err:
        assert "c2f_jax.sim.source:SimSequence" in str(err)
    else:
        assert factory.__name__ == "SimSequence"


def test_warning_category_is_filterable(tmp_path):
    make_kitti(tmp_path)
    (tmp_path / "sequences/00/velodyne/000000.bin").write_bytes(b"")
    with pytest.warns(DatasetWarning, match="empty"):
        KittiOdometry(tmp_path, "00")[0]
