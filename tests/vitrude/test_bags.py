import logging

import cv2
import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from tests.conftest import tiny_scene
from vitrude.bags import (
    TOPIC_ODOM,
    BagReader,
    BagWriter,
    TopicChoice,
    decode_compressed,
    decode_raw,
)
from vitrude.camera import CameraIntrinsics, CameraMount
from vitrude.errors import BagError, ImageDecodeError, OutputError
from vitrude.sim.simulate import make_renderer, plan_simulation, render_frame, write_simulation

EXPECTED_TYPES = {
    "/camera/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
    "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
    "/odom": "nav_msgs/msg/Odometry",
    "/tf_static": "tf2_msgs/msg/TFMessage",
    "/gnss/fix": "sensor_msgs/msg/NavSatFix",
    "/ground_truth/odom": "nav_msgs/msg/Odometry",
}


def _jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", image[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize("fmt", ["mcap", "sqlite3", "ros1"])
def test_simulated_bag_opens_with_anyreader_with_the_right_topics(tmp_path, fmt):
    sim = plan_simulation(tiny_scene(duration_s=2.0))
    out = write_simulation(sim, tmp_path, fmt, workers=1)
    assert out.bag.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([out.bag.name, "truth", "scene.yaml"])
    with AnyReader([out.bag]) as reader:
        topics = {name: (info.msgtype, info.msgcount) for name, info in reader.topics.items()}
    assert {k: v[0] for k, v in topics.items()} == EXPECTED_TYPES
    assert topics["/camera/image_raw/compressed"][1] == 10  # 2 s x 5 fps
    assert topics["/camera/camera_info"][1] == 10
    assert topics["/odom"][1] == topics["/ground_truth/odom"][1] == 50  # 2 s x 25 Hz (tiny scene)
    assert topics["/gnss/fix"][1] == 2
    assert topics["/tf_static"][1] == 1


def test_truth_files_are_complete(tiny_run):
    sim, out = tiny_run
    trunks = np.genfromtxt(out.truth_dir / "trunks.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert len(trunks) == len(sim.world.plants)
    assert set(trunks["kind"]) == {"trunk", "mast"}
    tum = np.loadtxt(out.truth_dir / "trajectory.tum")
    assert tum.shape == (len(sim.odometry.stamps_ns), 8)
    vis = np.genfromtxt(out.truth_dir / "visible.csv", delimiter=",", names=True)
    assert vis.dtype.names == (
        "stamp_ns",
        "trunk_id",
        "u_px",
        "v_base_px",
        "v_top_px",
        "width_px",
        "occluded_fraction",
        "u_base_px",
        "u_top_px",
    )
    assert len(np.unique(vis["stamp_ns"])) == len(sim.frame_stamps_ns)
    assert (out.bag.parent / "scene.yaml").read_text().count("seed:") == 1


def test_reader_streams_frames_and_odometry_as_written(tiny_run):
    sim, out = tiny_run
    renderer = make_renderer(sim)
    with BagReader(out.bag) as reader:
        frames = list(reader.frames())
        odometry = list(reader.odometry())
        intrinsics = reader.camera_intrinsics()
        mount = reader.camera_mount()
    assert [f.stamp_ns for f in frames] == sim.frame_stamps_ns.tolist()
    expected = render_frame(sim, renderer, 4)
    decoded_expected = decode_compressed(expected.jpeg)
    assert np.array_equal(frames[4].image, decoded_expected)
    assert len(odometry) == len(sim.odometry.stamps_ns)
    poses = np.array([o.pose_odom_base.as_array() for o in odometry])
    assert poses[:, :2] == pytest.approx(sim.odometry.poses_xyyaw[:, :2], abs=1e-9)
    assert odometry[-1].covariance == pytest.approx(sim.odometry.covariances[-1])
    assert intrinsics == sim.scene.camera.intrinsics
    for name in ("x_m", "y_m", "z_m", "yaw_deg", "pitch_deg", "roll_deg"):
        assert getattr(mount, name) == pytest.approx(getattr(sim.scene.camera.mount, name), abs=1e-6)


def test_raw_images_round_trip_exactly(tmp_path):
    sim = plan_simulation(tiny_scene(duration_s=1.0, camera={"compressed": False}))
    out = write_simulation(sim, tmp_path, "ros1", workers=1)
    renderer = make_renderer(sim)
    with BagReader(out.bag) as reader:
        frames = list(reader.frames())
    assert len(frames) == 5
    assert np.array_equal(frames[2].image, render_frame(sim, renderer, 2).image)


def test_existing_output_is_not_overwritten(tiny_run, tmp_path):
    sim = plan_simulation(tiny_scene(duration_s=1.0))
    write_simulation(sim, tmp_path, "mcap")
    before = (tmp_path / "truth" / "trunks.csv").read_bytes()
    with pytest.raises(OutputError, match="already exist"):
        write_simulation(sim, tmp_path, "mcap")
    assert (tmp_path / "truth" / "trunks.csv").read_bytes() == before
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())


# ---- bad input ------------------------------------------------------------------------------


def _write_frames(path, images, stamps, fmt="mcap", topic="/camera/image_raw/compressed", receive=None):
    with BagWriter(path, fmt) as writer:
        for i, (img, stamp) in enumerate(zip(images, stamps, strict=True)):
            data = img if isinstance(img, bytes) else _jpeg(img)
            writer.write_compressed_image(
                stamp, data, "camera_optical", topic=topic, receive_ns=None if receive is None else receive[i]
            )


def _images(n, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(n)]


def test_missing_and_garbage_bags(tmp_path):
    with pytest.raises(BagError, match="no such bag"), BagReader(tmp_path / "nope.mcap"):
        pass
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    with pytest.raises(BagError, match="not a bag"), BagReader(text):
        pass
    garbage = tmp_path / "broken.mcap"
    garbage.write_bytes(np.random.default_rng(0).integers(0, 255, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(BagError, match="cannot read this bag"), BagReader(garbage):
        pass
    truncated = tmp_path / "cut.bag"
    _write_frames(truncated, _images(3), [1, 2, 3], fmt="ros1")
    truncated.write_bytes(truncated.read_bytes()[:3000])
    with pytest.raises(BagError, match="cut.bag"), BagReader(truncated) as reader:
        list(reader.frames())


def test_empty_bag(tmp_path):
    path = tmp_path / "empty.mcap"
    with BagWriter(path, "mcap"):
        pass
    with BagReader(path) as reader, pytest.raises(BagError, match="holds no messages"):
        reader.require_messages()


def test_bag_without_images_or_odometry(tmp_path):
    path = tmp_path / "odom_only.mcap"
    with BagWriter(path, "mcap") as writer:
        writer.write_odometry(TOPIC_ODOM, 5, np.zeros(3), np.eye(3), (0.0, 0.0), "odom")
    with BagReader(path) as reader:
        with pytest.raises(BagError, match=r"no image topic .*topics are: /odom"):
            list(reader.frames())
        assert len(list(reader.odometry())) == 1
    path2 = tmp_path / "images_only.mcap"
    _write_frames(path2, _images(2), [1, 2])
    with BagReader(path2) as reader, pytest.raises(BagError, match="no odometry topic"):
        list(reader.odometry())


def test_corrupt_jpeg_mid_bag_is_skipped_and_counted(tmp_path, caplog):
    images = _images(5)
    data = [_jpeg(im) for im in images]
    data[2] = data[2][: len(data[2]) // 2]  # truncated mid-transfer
    data[3] = b"\xff\xd8" + bytes(200) + b"\xff\xd9"  # header and trailer, garbage inside
    path = tmp_path / "corrupt.mcap"
    _write_frames(path, data, [10, 20, 30, 40, 50])
    with caplog.at_level(logging.WARNING), BagReader(path) as reader:
        frames = list(reader.frames())
        stats = reader.stats
    assert [f.stamp_ns for f in frames] == [10, 20, 50]
    assert stats.corrupt_images == 2 and stats.frames == 3
    assert "skipping frame at 30 ns" in caplog.text


def test_unsorted_header_stamps(tmp_path):
    path = tmp_path / "unsorted.mcap"
    _write_frames(path, _images(3), [10, 30, 20], receive=[10, 20, 30])
    with BagReader(path) as reader, pytest.raises(BagError, match=r"stamps go backwards \(20 ns after 30 ns\)"):
        list(reader.frames())


def test_repeated_stamps_are_skipped(tmp_path):
    path = tmp_path / "dup.mcap"
    _write_frames(path, _images(3), [10, 10, 20], receive=[10, 11, 20])
    with BagReader(path) as reader:
        assert [f.stamp_ns for f in reader.frames()] == [10, 20]
        assert reader.stats.duplicate_stamps == 1


def test_unknown_encoding_is_an_error(tmp_path):
    path = tmp_path / "float.mcap"
    with BagWriter(path, "mcap") as writer:
        writer.write_raw_image(5, np.zeros((4, 4), np.float32), "camera_optical", encoding="32FC1")
    with BagReader(path) as reader, pytest.raises(ImageDecodeError, match="unknown image encoding '32FC1'"):
        list(reader.frames())


def test_several_image_topics_are_listed(tmp_path):
    path = tmp_path / "two.mcap"
    img = _images(1)[0]
    with BagWriter(path, "mcap") as writer:
        writer.write_compressed_image(5, _jpeg(img), "cam", topic="/left/image/compressed")
        writer.write_compressed_image(6, _jpeg(img), "cam", topic="/right/image/compressed")
    with (
        BagReader(path) as reader,
        pytest.raises(
            BagError, match=r"several image topics fit: /left/image/compressed.*/right/image/compressed.*--image-topic"
        ),
    ):
        reader.image_topic()
    with BagReader(path, TopicChoice(image="/right/image/compressed")) as reader:
        assert [f.stamp_ns for f in reader.frames()] == [6]
    with BagReader(path, TopicChoice(image="/nope")) as reader, pytest.raises(BagError, match="no topic '/nope'"):
        reader.image_topic()


# ---- image decoding, known answers ----------------------------------------------------------


def test_decode_raw_encodings():
    rgb = np.random.default_rng(1).integers(0, 255, (6, 8, 3), dtype=np.uint8)
    assert np.array_equal(decode_raw(rgb.ravel(), "rgb8", 6, 8, 24), rgb)
    assert np.array_equal(decode_raw(rgb[:, :, ::-1].copy().ravel(), "bgr8", 6, 8, 24), rgb)
    padded = np.zeros((6, 30), np.uint8)  # step larger than width * 3
    padded[:, :24] = rgb.reshape(6, 24)
    assert np.array_equal(decode_raw(padded.ravel(), "rgb8", 6, 8, 30), rgb)
    gray = rgb[:, :, 0].copy()
    out = decode_raw(gray.ravel(), "mono8", 6, 8, 8)
    assert np.array_equal(out[..., 0], gray) and np.array_equal(out[..., 2], gray)
    g16 = (gray.astype(np.uint16) << 8) | 0x7F
    assert np.array_equal(decode_raw(g16.view(np.uint8).ravel(), "mono16", 6, 8, 16)[..., 1], gray)
    rgba = np.dstack([rgb, np.full((6, 8), 255, np.uint8)])
    assert np.array_equal(decode_raw(rgba.ravel(), "rgba8", 6, 8, 32), rgb)


def test_decode_bayer_and_yuv_of_a_flat_colour():
    colour = np.array([200, 120, 40], np.uint8)
    bayer = np.zeros((8, 8), np.uint8)  # RGGB
    bayer[0::2, 0::2], bayer[0::2, 1::2], bayer[1::2, 0::2], bayer[1::2, 1::2] = (
        colour[0],
        colour[1],
        colour[1],
        colour[2],
    )
    out = decode_raw(bayer.ravel(), "bayer_rggb8", 8, 8, 8)
    assert out[2:-2, 2:-2].reshape(-1, 3).mean(axis=0) == pytest.approx(colour, abs=2)
    uyvy = np.tile(np.array([128, 90, 128, 90], np.uint8), 4 * 4)  # neutral chroma, Y = 90
    out = decode_raw(uyvy, "yuv422", 4, 4, 8)
    assert np.all(np.abs(out.astype(int) - out[..., :1].astype(int)) <= 1)  # grey


def test_decode_compressed_rejects_truncation_and_garbage():
    img = _images(1)[0]
    good = _jpeg(img)
    assert decode_compressed(good).shape == img.shape
    with pytest.raises(ImageDecodeError, match="truncated"):
        decode_compressed(good[:-100])
    with pytest.raises(ImageDecodeError, match="neither JPEG nor PNG"):
        decode_compressed(b"GIF89a" + bytes(100))
    ok, png = cv2.imencode(".png", np.ascontiguousarray(img[:, :, ::-1]))  # OpenCV writes BGR
    assert np.array_equal(decode_compressed(png.tobytes(), "png"), img)


def test_intrinsics_and_mount_from_bag_written_by_hand(tmp_path):
    path = tmp_path / "cam.bag"
    k = CameraIntrinsics(width_px=720, height_px=540, fx_px=610.0, fy_px=612.0, cx_px=355.0, cy_px=270.5)
    mount = CameraMount(x_m=0.4, y_m=0.1, z_m=0.9, yaw_deg=30.0, pitch_deg=6.0)
    with BagWriter(path, "ros1") as writer:
        # a chain base_link -> camera_link -> camera_optical, as real robots publish
        writer.write_tf_static(1, "base_link", "camera_link", mount.translation_base_m, (0, 0, 0, 1))
        writer.write_tf_static(1, "camera_link", "camera_optical", np.zeros(3), mount.quaternion_xyzw())
        writer.write_camera_info(2, k, "camera_optical")
        writer.write_compressed_image(2, _jpeg(_images(1)[0]), "camera_optical")
    with BagReader(path) as reader:
        assert reader.camera_intrinsics() == k
        got = reader.camera_mount()
    assert got is not None
    assert (got.x_m, got.y_m, got.z_m) == pytest.approx((0.4, 0.1, 0.9))
    assert (got.yaw_deg, got.pitch_deg) == pytest.approx((30.0, 6.0))


def test_a_camera_without_tf_static_has_no_mount(tmp_path):
    """Images and odometry, no /tf_static: no mount (rosbags reads every topic when asked for
    none: the odometry was read as transforms, a traceback in `vitrude detect` and `localize`)."""
    path = tmp_path / "no_tf.mcap"
    with BagWriter(path, "mcap") as writer:
        writer.write_odometry(TOPIC_ODOM, 1, np.zeros(3), np.eye(3), (0.0, 0.0), "odom")
        writer.write_compressed_image(2, _jpeg(_images(1)[0]), "camera_optical")
    with BagReader(path) as reader:
        assert reader.static_transforms() == {}
        assert reader.camera_mount() is None
        assert len(list(reader.odometry())) == 1


def _bag_images(path):
    with BagReader(path) as reader:
        return [f.image for f in reader.frames()]


def test_same_seed_same_run_other_seed_other_vineyard(tmp_path):
    """Whole runs: identical truth files and identical images for a seed, whether one process
    renders or two; another seed gives another vineyard."""
    sim = plan_simulation(tiny_scene(duration_s=2.4))
    one = write_simulation(sim, tmp_path / "a", "mcap", workers=1)
    two = write_simulation(plan_simulation(tiny_scene(duration_s=2.4)), tmp_path / "b", "mcap", workers=2)
    for name in ("trunks.csv", "trajectory.tum", "visible.csv"):
        assert (one.truth_dir / name).read_bytes() == (two.truth_dir / name).read_bytes()
    images_one, images_two = _bag_images(one.bag), _bag_images(two.bag)
    assert len(images_one) == 12
    assert all(np.array_equal(a, b) for a, b in zip(images_one, images_two, strict=True))
    other = write_simulation(plan_simulation(tiny_scene(duration_s=2.4, seed=99)), tmp_path / "c", "mcap")
    assert (other.truth_dir / "trunks.csv").read_bytes() != (one.truth_dir / "trunks.csv").read_bytes()
    assert not np.array_equal(_bag_images(other.bag)[5], images_one[5])
