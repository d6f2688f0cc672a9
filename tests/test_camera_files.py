"""File sources on real files written here: video codecs, image folders, rosbag2 / ROS 1 bags.

Every test writes small real files (160x96, 20-30 frames) with real encoders
(OpenCV, PyAV/libx264, rosbags writers) and reads them back through the
registry, checking frame count, order, stamps, content and the error paths.
"""

from __future__ import annotations

import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
import yaml

from vehicle_nlos import drive as drive_format
from vehicle_nlos.camera import SOURCES, kind_of_path, source_class, source_for_drive, source_for_path
from vehicle_nlos.camera.bag import decode_image
from vehicle_nlos.camera.writers import damage_packet, pattern_frames, write_bag, write_images, write_video
from vehicle_nlos.errors import SourceError

H, W, N, FPS = 96, 160, 30, 30.0


def read_all(source) -> list:
    with source:
        out = []
        while (frame := source.read()) is not None:
            out.append(frame)
    return out


def gray(f: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(f, cv2.COLOR_BGR2GRAY)


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    return pattern_frames(N)


# ---------------------------------------------------------------- video

CODECS = {"mp4v": ".mp4", "ffv1": ".mkv", "mjpg": ".avi", "h264": ".mp4"}
LOSSY_TOL = {"mp4v": 6.0, "ffv1": 0.5, "mjpg": 6.0, "h264": 6.0}  # mean |error| in grey levels


@pytest.mark.parametrize("encoding", ["mono8", "bgr8"])
@pytest.mark.parametrize("codec", list(CODECS))
def test_video_round_trip(tmp_path, frames, codec, encoding):
    path = write_video(tmp_path / f"v{CODECS[codec]}", frames, FPS, codec)
    out = read_all(source_for_path(path, fps=FPS, encoding=encoding))

    assert len(out) == N and all(f.valid for f in out)
    assert [f.seq for f in out] == list(range(N))
    assert [f.stamp for f in out] == [k / FPS for k in range(N)]  # drive-format: frame k at k / fps
    assert sum(f.dropped for f in out) == 0
    for f, ref in zip(out, frames):
        assert f.image.dtype == np.uint8 and f.image.flags.c_contiguous
        if encoding == "bgr8":
            assert f.image.shape == (H, W, 3)
            assert np.abs(f.image.astype(float) - ref).mean() < LOSSY_TOL[codec]
        else:
            assert f.image.shape == (H, W)
            # luma up to the video's range convention (limited-range Y planes are an affine map)
            assert np.corrcoef(f.image.ravel(), gray(ref).ravel())[0, 1] > 0.99
    means = [f.image.mean() for f in out]
    assert np.all(np.diff(means) > 0)  # decoded in presentation order


def test_mono8_of_yuv_video_is_the_y_plane_in_full_range(tmp_path):
    """mono8 from YUV video is the decoder's luma plane; a limited-range one (16-235, what an encoder stores
    unless it says full range) stretched to 0-255 as FFmpeg's own conversion to BGR stretches it: the same
    grey levels as bgr8, as the OpenCV fallback and as the frames themselves. A full-range plane (the sim's
    yuvj420p) is the stored luma exactly."""
    from vehicle_nlos.camera.video import LIMITED_TO_FULL, limited_range

    rng = np.random.default_rng(3)
    frames = [cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), (7, 7), 2) for _ in range(5)]
    path = write_video(tmp_path / "y.mkv", frames, FPS, "ffv1-yuv")  # lossless in YUV 4:2:0, limited range
    mono = read_all(source_for_path(path, fps=FPS, encoding="mono8"))
    bgr = read_all(source_for_path(path, fps=FPS, encoding="bgr8"))
    # the stored Y plane, 16 + 219/255 of these, was up to 12 levels off at this frame's extremes
    assert np.abs(mono[2].image.astype(float) - gray(frames[2])).max() <= 3.0
    assert np.abs(mono[2].image.astype(float) - gray(bgr[2].image)).max() <= 3.0
    assert limited_range("yuv420p", 0) and limited_range("nv12", 1)
    assert not limited_range("yuvj420p", 0) and not limited_range("yuv420p", 2) and not limited_range("gray", 0)
    assert LIMITED_TO_FULL[16] == 0 and LIMITED_TO_FULL[235] == 255 and LIMITED_TO_FULL[0] == 0


def test_a_full_range_video_is_read_as_stored(tmp_path):
    """The simulator's full-range H.264 (yuvj420p, here lossless at crf 0): mono8 is its luma exactly, with no
    stretch (every committed drive is such a video)."""
    from vehicle_nlos.sim.codec import CodecSpec, VideoWriter

    rng = np.random.default_rng(4)
    frames = [rng.integers(0, 256, (96, 192), dtype=np.uint8) for _ in range(3)]
    writer = VideoWriter(tmp_path / "full.mp4", CodecSpec(name="h264", crf=0), 192, 96, FPS)
    for f in frames:
        writer.write(f)
    writer.close()
    out = read_all(source_for_path(tmp_path / "full.mp4", fps=FPS, encoding="mono8"))
    assert len(out) == 3 and all(np.array_equal(o.image, f) for o, f in zip(out, frames))


def test_video_container_clock_and_opencv_backend(tmp_path, frames):
    path = write_video(tmp_path / "v.mkv", frames, FPS, "ffv1")  # Matroska stores milliseconds
    container = read_all(source_class("video")(path, fps=FPS, clock="container"))
    stamps = np.array([f.stamp for f in container])
    assert np.all(np.abs(stamps - np.arange(N) / FPS) < 1e-3) and np.any(stamps != np.arange(N) / FPS)
    assert np.allclose(stamps * 1000, np.round(stamps * 1000))

    via_cv = read_all(source_class("video")(path, fps=FPS, backend="opencv", encoding="bgr8"))
    assert [f.seq for f in via_cv] == list(range(N))
    assert [f.stamp for f in via_cv] == [k / FPS for k in range(N)]
    assert np.abs(via_cv[7].image.astype(float) - frames[7]).mean() < 0.5


def test_a_container_rate_that_contradicts_fps_is_reported_and_frames_are_counted(tmp_path, frames, caplog):
    path = write_video(tmp_path / "v25.mp4", frames, 25.0, "h264")
    out = read_all(source_for_path(path, fps=FPS))
    assert [f.seq for f in out] == list(range(N)) and [f.stamp for f in out] == [k / FPS for k in range(N)]
    assert sum(f.dropped for f in out) == 0  # not "every sixth frame dropped"
    assert any("container says 25.000 fps" in r.getMessage() for r in caplog.records)


def test_a_late_timestamp_is_jitter_not_a_lost_frame():
    """Frame k is at k / fps: one container time 0.6 of a period late was taken for the next slot, a
    phantom drop that shifted every later frame by 1 / fps; a frame a whole period late is a drop."""
    from vehicle_nlos.camera.base import NominalClock

    clock = NominalClock(30.0)
    times = [k / 30 for k in range(10)] + [10.6 / 30] + [k / 30 for k in range(11, 20)] + [21 / 30]
    out = [clock.next(t) for t in times]
    assert [seq for seq, _, _ in out] == [*range(20), 21] and [d for _, _, d in out] == [0] * 20 + [1]
    assert out[19][1] == 19 / 30


def test_frames_missing_from_the_file_are_counted_as_dropped(tmp_path, frames):
    path = tmp_path / "gap.mp4"
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.codec_context.time_base = Fraction(1, 30)
        for k, f in enumerate(frames):
            if k in (10, 11, 12):
                continue  # the recorder lost three frames
            vf = av.VideoFrame.from_ndarray(f, format="bgr24")
            vf.pts = k
            c.mux(s.encode(vf))
        c.mux(s.encode())
    out = read_all(source_for_path(path, fps=FPS))
    assert len(out) == N - 3
    after = next(f for f in out if f.seq > 9)
    assert (after.seq, after.dropped, after.stamp) == (13, 3, 13 / FPS)
    assert [f.seq for f in out] == [k for k in range(N) if k not in (10, 11, 12)]


# frames the damage reaches in display order: OpenCV writes mp4v and FFV1 with a key frame every 12
# frames (the damage propagates to the next key frame, 24); MJPG is intra-only; H.264 gets a 10-frame GOP.
DAMAGE = {"mp4v": range(15, 24), "ffv1": range(15, 24), "mjpg": range(15, 16), "h264": None}


@pytest.mark.parametrize("codec", list(CODECS))
def test_corrupt_frame_mid_file_is_reported_and_skipped(tmp_path, frames, codec, caplog):
    path = write_video(tmp_path / f"bad{CODECS[codec]}", frames, FPS, codec, gop=10)
    damaged = damage_packet(path, 15)
    source = source_for_path(path, fps=FPS, encoding="bgr8")
    out = read_all(source)

    bad = [f for f in out if not f.valid]
    assert bad, "the damaged frame must be flagged, not passed on"
    assert all(f.image is None and f.error for f in bad)
    # at its place in display order (H.264 reorders B-frames); B-frames shown before it are decoded after it,
    # from it, and are invalid too
    assert [f.seq for f in bad if f.error.startswith("decode error")][0] == damaged and bad[0].seq <= damaged
    if DAMAGE[codec] is not None:
        assert [f.seq for f in bad] == list(DAMAGE[codec])
    else:
        assert max(f.seq for f in bad) < 20  # the key frame at 20 ends the damage
    assert out[-1].seq == N - 1 and out[-1].valid  # the stream went on to the end
    assert len(out) + sum(f.dropped for f in out) == N  # every frame accounted for
    assert [f.seq for f in out] == sorted({f.seq for f in out})  # in order, no duplicates
    for f in out:  # and no damaged frame slipped through as valid
        if f.valid:
            assert np.abs(f.image.astype(float) - frames[f.seq]).mean() < LOSSY_TOL[codec]
    assert source.stats.invalid == len(bad) and source.stats.frames == len(out) - len(bad)
    assert any("invalid" in r.getMessage() for r in caplog.records)


def test_video_errors_are_clear(tmp_path):
    with pytest.raises(SourceError, match="no such video file"):
        source_for_path(tmp_path / "missing.mp4").open()
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"this is not a video" * 50)
    with pytest.raises(SourceError, match=r"junk\.mp4.*not a readable video"):
        source_for_path(junk).open()


# ---------------------------------------------------------------- image folder

def test_image_folder_sorted_by_name_with_an_unreadable_file(tmp_path, frames):
    folder = write_images(tmp_path / "imgs", frames[:20])
    (folder / "000007.png").write_bytes(b"\x89PNG broken")
    (folder / "notes.txt").write_text("ignored")
    for encoding in ("bgr8", "mono8"):
        out = read_all(source_for_path(folder, fps=10.0, encoding=encoding))
        assert [f.seq for f in out] == list(range(20))
        assert [f.stamp for f in out] == [k / 10.0 for k in range(20)]
        assert [f.valid for f in out].count(False) == 1 and not out[7].valid
        assert "000007.png" in out[7].error
        ref = frames[12] if encoding == "bgr8" else gray(frames[12])
        assert np.abs(out[12].image.astype(int) - ref).max() <= 1  # PNG is lossless (grey: own rounding)


def test_image_folder_errors(tmp_path, frames):
    with pytest.raises(SourceError, match="no such image folder"):
        source_class("images")(tmp_path / "nope").open()
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="holds no images"):
        source_class("images")(tmp_path / "empty").open()
    folder = write_images(tmp_path / "mixed", frames[:3])
    cv2.imwrite(str(folder / "000003.png"), frames[3][:50])
    out = read_all(source_class("images")(folder))
    assert [f.valid for f in out] == [True, True, True, False] and "differs" in out[3].error


def test_a_stray_first_image_of_another_size_is_the_one_invalid_frame(tmp_path, frames):
    """The folder's size is the most common among its first images: a first file of another size
    (a thumbnail) is refused, not every frame after it (which the first frame's size did)."""
    from vehicle_nlos.camera.readahead import ReadAhead

    folder = write_images(tmp_path / "stray", frames[:8])
    cv2.imwrite(str(folder / "000000.png"), cv2.resize(frames[0], None, fx=0.5, fy=0.5))
    for src in (source_class("images")(folder), ReadAhead(source_class("images")(folder), 2)):
        out = read_all(src)
        assert [f.valid for f in out] == [False] + [True] * 7
        h, w = frames[0].shape[:2]
        assert f"differs from the folder's (most of its first 5 images) {w}x{h}" in out[0].error


def _palette_frames(n: int) -> list[np.ndarray]:
    """Pattern frames in the colours of OpenCV's GIF palette (3-3-2 bits: blue in steps of 85, green and red
    of 36), so that a GIF holds them exactly and any difference read back is the decoder's."""
    out = []
    for f in pattern_frames(n):
        b = np.rint(f[..., 0] / 85.0) * 85
        gr = np.minimum(np.rint(f[..., 1:] / 36.0), 7) * 36
        out.append(np.dstack([b, gr]).astype(np.uint8))
    return out


# the further formats this OpenCV decodes, each written losslessly (a GIF: in its palette)
FURTHER_FORMATS = {".jp2": [cv2.IMWRITE_JPEG2000_COMPRESSION_X1000, 1000], ".avif": [cv2.IMWRITE_AVIF_QUALITY, 100],
                   ".gif": [], ".apng": [], ".dib": []}


@pytest.mark.parametrize("suffix", list(FURTHER_FORMATS))
def test_image_folder_reads_the_further_formats_opencv_decodes(tmp_path, suffix):
    """JPEG 2000, AVIF, GIF, APNG and .dib frames come back as written, in both encodings (they were not
    listed: a folder of them "holds no images")."""
    frames = _palette_frames(6)
    folder = tmp_path / "imgs"
    folder.mkdir()
    for k, f in enumerate(frames):
        assert cv2.imwrite(str(folder / f"{k:06d}{suffix}"), f, FURTHER_FORMATS[suffix])
    for encoding in ("bgr8", "mono8"):
        out = read_all(source_for_path(folder, fps=10.0, encoding=encoding))
        assert len(out) == 6 and all(f.valid for f in out) and [f.seq for f in out] == list(range(6))
        for f, ref in zip(out, frames):
            ref = ref if encoding == "bgr8" else gray(ref)
            assert f.image.dtype == np.uint8 and f.image.shape == ref.shape
            assert np.abs(f.image.astype(int) - ref).max() <= (0 if encoding == "bgr8" else 1)  # grey: own rounding


def test_float_images_come_out_8_bit_as_16_bit_ones_do(tmp_path):
    """A PFM or a 32-bit float TIFF is 8-bit as a Radiance .hdr is by imread (1.0 -> 255, saturated) and as a
    16-bit PNG or TIFF is (its top 8 bits): the same picture in each is the same frame. imread's own 8-bit read
    of a PFM gave 0 and 1 (IMREAD_COLOR) or nothing (IMREAD_GRAYSCALE of a colour one), of a float TIFF nothing.
    Through a drive.yaml, upper-case suffixes."""
    frames = pattern_frames(4)
    bright = [f.astype(np.float32) / 255.0 for f in frames]
    bright[1][:8, :8] = 3.0  # above white: saturated, as imread does a .hdr's
    bright[2][:8, :8] = -1.0
    kinds = {"pfm": ".PFM", "hdr": ".hdr", "png16": ".png", "tiff32": ".tiff", "tiff16": ".tif"}
    for kind, suffix in kinds.items():
        (tmp_path / kind).mkdir()
        for k, f in enumerate(bright):
            image = np.rint(np.clip(f, 0, 1) * 65535).astype(np.uint16) if kind in ("png16", "tiff16") else f
            assert cv2.imwrite(str(tmp_path / kind / f"{k:06d}{suffix}"), image)
    grey_pfm = tmp_path / "pfm_grey"  # one channel: bgr8 is it three times
    grey_pfm.mkdir()
    for k, f in enumerate(frames):
        assert cv2.imwrite(str(grey_pfm / f"{k:06d}.pfm"), gray(f).astype(np.float32) / 255.0)
    expected = [np.rint(np.clip(f, 0, 1) * 255).astype(np.uint8) for f in bright]
    for encoding in ("bgr8", "mono8"):
        got = {}
        for kind in [*kinds, "pfm_grey"]:
            path = _drive(tmp_path, kind)
            d = drive_format.load(path)
            out = read_all(source_for_drive(d, encoding=encoding))
            assert len(out) == 4 and all(f.valid and f.image.dtype == np.uint8 for f in out)
            assert drive_format.frame_count(d) == 4  # what the truth.json beside a drive is held to
            got[kind] = out
        for k in range(4):
            ref = expected[k] if encoding == "bgr8" else gray(expected[k])
            assert np.array_equal(got["pfm"][k].image, ref)
            assert np.abs(got["hdr"][k].image.astype(int) - ref).max() <= 1  # RGBE: 8 bits of mantissa
            assert np.abs(got["png16"][k].image.astype(int) - ref).max() <= 1
            assert np.array_equal(got["tiff32"][k].image, ref)  # read as nothing before
            assert np.abs(got["tiff16"][k].image.astype(int) - ref).max() <= 1  # an integer TIFF: imread's read
            grey = gray(frames[k])
            assert np.array_equal(got["pfm_grey"][k].image, grey if encoding == "mono8" else cv2.merge([grey] * 3))
        assert got["pfm"][1].image[:8, :8].min() == 255 and got["pfm"][2].image[:8, :8].max() == 0


# ---------------------------------------------------------------- bags

BAGS = {"sqlite3": "bag2_sqlite", "mcap": "bag2_mcap", "ros1": "bag1.bag", "ros1_mcap": "bag1.mcap"}


@pytest.mark.parametrize("compressed", [False, True], ids=["Image", "CompressedImage"])
@pytest.mark.parametrize("storage", list(BAGS))
def test_bag_round_trip(tmp_path, frames, storage, compressed):
    path = write_bag(tmp_path / BAGS[storage], frames[:20], FPS, storage=storage, compressed=compressed)
    assert kind_of_path(path) == "bag"
    for encoding in ("bgr8", "mono8"):
        out = read_all(source_for_path(path, topic="/camera/image_raw", fps=FPS, encoding=encoding))
        assert len(out) == 20 and all(f.valid for f in out)
        assert [f.seq for f in out] == list(range(20))
        assert np.allclose([f.stamp for f in out], np.arange(20) / FPS, atol=1e-9)  # header stamps
        for f, ref in zip(out, frames):
            ref = ref if encoding == "bgr8" else gray(ref)
            err = np.abs(f.image.astype(float) - ref).mean()
            assert err < (3.0 if compressed else 1e-9)


def test_mcap_file_and_db3_file_directly(tmp_path, frames):
    for storage, suffix in (("mcap", ".mcap"), ("sqlite3", ".db3")):
        folder = write_bag(tmp_path / storage, frames[:5], FPS, storage=storage)
        (file,) = folder.glob(f"*{suffix}")
        out = read_all(source_for_path(file, topic="/camera/image_raw", fps=FPS, encoding="bgr8"))
        assert len(out) == 5 and np.array_equal(out[4].image, frames[4])


def test_bag_gap_is_dropped_and_bad_message_is_invalid(tmp_path, frames):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    path = tmp_path / "gappy"
    with Writer(path, version=9) as w:
        conn = w.add_connection("/cam", "sensor_msgs/msg/Image", typestore=store)
        for k in [0, 1, 2, 3, 6, 7]:  # 4 and 5 were never recorded
            f = frames[k]
            step = W * 3 if k != 3 else W * 3 + 999  # frame 3 claims more bytes than it has
            ns = 5_000_000_000 + int(k * 1e9 / FPS)
            header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9,
                                              nanosec=ns % 10**9), frame_id="cam")
            msg = T["sensor_msgs/msg/Image"](header=header, height=H, width=W, encoding="bgr8", is_bigendian=0,
                                             step=step, data=f.reshape(-1))
            w.write(conn, ns, store.serialize_cdr(msg, "sensor_msgs/msg/Image"))
    out = read_all(source_for_path(path, topic="/cam", fps=FPS, encoding="bgr8"))
    assert [f.seq for f in out] == [0, 1, 2, 3, 6, 7]
    assert [f.valid for f in out] == [True, True, True, False, True, True]
    assert "step" in out[3].error
    assert out[4].dropped == 2 and np.isclose(out[4].stamp, 6 / FPS)
    assert np.array_equal(out[5].image, frames[7])


def _stamped_bag(path, frames, items):
    """A rosbag2 bag of /cam images: ``items`` are (log time ns, header stamp ns or 0, frame index, damage)."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    with Writer(path, version=9) as w:
        conn = w.add_connection("/cam", "sensor_msgs/msg/Image", typestore=store)
        for log_ns, ns, k, damage in items:
            header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9,
                                              nanosec=ns % 10**9), frame_id="cam")
            msg = T["sensor_msgs/msg/Image"](header=header, height=H, width=W, encoding="bgr8", is_bigendian=0,
                                             step=W * 3, data=frames[k].reshape(-1))
            raw = store.serialize_cdr(msg, "sensor_msgs/msg/Image")
            w.write(conn, log_ns, raw[:7] if damage else raw)
    return path


def test_a_bag_stamp_out_of_order_is_put_back_in_order_and_is_no_drop(tmp_path, frames):
    """Header stamps of a publisher that sent frames 4 and 5 out of order: the frames come in stamp order,
    their numbers 0..7 with no drop (the swap was a false drop that shifted every later frame number), and
    stamps stay increasing (time ran back in alerts.csv, which reads as a new drive downstream)."""
    items = [(5 * 10**9 + int(i * 1e9 / FPS), 5 * 10**9 + int(k * 1e9 / FPS), k, False)
             for i, k in enumerate([0, 1, 2, 3, 5, 4, 6, 7])]
    out = read_all(source_for_path(_stamped_bag(tmp_path / "jumbled", frames, items), topic="/cam", fps=FPS,
                                   encoding="bgr8"))
    assert [f.seq for f in out] == list(range(8)) and sum(f.dropped for f in out) == 0
    assert all(np.array_equal(f.image, frames[k]) for f, k in zip(out, range(8)))
    assert [f.stamp for f in out] == pytest.approx([k / FPS for k in range(8)], abs=1e-6)


@pytest.mark.parametrize("case", ["zero_first", "undecodable"])
def test_a_bag_keeps_one_clock_when_a_message_has_no_header_stamp(tmp_path, frames, case):
    """Sim-time header stamps (from 100 s) and wall-clock log times (an epoch): a first frame stamped 0 (a
    driver not yet stamping) or an undecodable message is placed by log time moved onto header time. Mixing
    the clocks pinned every frame at 0 s, or put the rest 1.7e9 s on with as many dropped frames."""
    wall, sim = 1_700_000_000 * 10**9, 100 * 10**9
    period = int(1e9 / FPS)
    items = [(wall + k * period + 3_000_000, 0 if (case == "zero_first" and k == 0) else sim + k * period, k,
              case == "undecodable" and k == 2) for k in range(6)]
    out = read_all(source_for_path(_stamped_bag(tmp_path / case, frames, items), topic="/cam", fps=FPS,
                                   encoding="bgr8"))
    assert [f.seq for f in out] == list(range(6)) and sum(f.dropped for f in out) == 0
    assert [f.stamp for f in out] == pytest.approx([k / FPS for k in range(6)], abs=1e-3)
    assert [f.valid for f in out] == [case != "undecodable" or k != 2 for k in range(6)]


def test_a_bag_damaged_in_the_middle_ends_with_an_invalid_frame(tmp_path, frames):
    """A damaged page of a rosbag2 sqlite3 bag (the storage library's own error, not one rosbags wraps): the
    frames before it, then one invalid frame saying the bag is unreadable from there (the error reached the
    caller)."""
    path = write_bag(tmp_path / "dmg", frames[:20], FPS, storage="sqlite3")
    db = next(path.glob("*.db3"))
    raw = bytearray(db.read_bytes())
    raw[len(raw) // 2:len(raw) // 2 + 4096] = b"\xff" * 4096
    db.write_bytes(bytes(raw))
    out = read_all(source_for_path(path, topic="/camera/image_raw", fps=FPS, encoding="bgr8"))
    assert out and not out[-1].valid and "unreadable from here on" in out[-1].error
    assert all(f.valid for f in out[:-1]) and len(out) < 20


def _image_msg(encoding: str, data: np.ndarray, step: int | None = None, bigendian: int = 0):
    from rosbags.typesys import Stores, get_typestore

    T = get_typestore(Stores.ROS2_HUMBLE).types
    h, w = data.shape[:2]
    raw = np.ascontiguousarray(data).view(np.uint8).reshape(h, -1)
    if step is not None:
        raw = np.hstack([raw, np.zeros((h, step - raw.shape[1]), np.uint8)])
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="c")
    return T["sensor_msgs/msg/Image"](header=header, height=h, width=w, encoding=encoding, is_bigendian=bigendian,
                                      step=raw.shape[1], data=raw.reshape(-1))


def test_image_message_encodings(frames):
    bgr = frames[5]
    g = gray(bgr)
    assert np.array_equal(decode_image(_image_msg("rgb8", bgr[..., ::-1]), "bgr8"), bgr)
    assert np.array_equal(decode_image(_image_msg("rgb8", bgr[..., ::-1]), "mono8"), g)
    assert np.array_equal(decode_image(_image_msg("bgr8", bgr, step=W * 3 + 16), "bgr8"), bgr)  # row padding
    bgra = cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA)
    assert np.array_equal(decode_image(_image_msg("bgra8", bgra), "bgr8"), bgr)
    assert np.array_equal(decode_image(_image_msg("mono8", g), "bgr8"), cv2.cvtColor(g, cv2.COLOR_GRAY2BGR))
    g16 = g.astype(np.uint16) << 8 | 0x5A
    assert np.array_equal(decode_image(_image_msg("mono16", g16.astype("<u2")), "mono8"), g)
    assert np.array_equal(decode_image(_image_msg("16UC1", g16.astype(">u2"), bigendian=1), "mono8"), g)
    bgr16 = bgr.astype(np.uint16) << 8 | 0x33  # 16-bit colour (was unsupported: every frame invalid)
    assert np.array_equal(decode_image(_image_msg("bgr16", bgr16.astype("<u2")), "bgr8"), bgr)
    assert np.array_equal(decode_image(_image_msg("rgb16", bgr16[..., ::-1].astype(">u2"), bigendian=1), "mono8"), g)
    rgba16 = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGBA).astype(np.uint16) << 8
    assert np.array_equal(decode_image(_image_msg("rgba16", rgba16.astype("<u2")), "bgr8"), bgr)
    # Bayer RGGB mosaic of the frame: demosaicked back close to the original
    mosaic = np.zeros((H, W), np.uint8)
    mosaic[0::2, 0::2] = bgr[0::2, 0::2, 2]
    mosaic[0::2, 1::2] = bgr[0::2, 1::2, 1]
    mosaic[1::2, 0::2] = bgr[1::2, 0::2, 1]
    mosaic[1::2, 1::2] = bgr[1::2, 1::2, 0]
    assert np.abs(decode_image(_image_msg("bayer_rggb8", mosaic), "bgr8").astype(float) - bgr).mean() < 4.0
    # packed YUV 4:2:2 (UYVY): luma is every second byte
    yuv = cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV)
    uyvy = np.zeros((H, W, 2), np.uint8)
    uyvy[..., 1] = yuv[..., 0]
    uyvy[:, 0::2, 0] = yuv[:, 0::2, 1]
    uyvy[:, 1::2, 0] = yuv[:, 0::2, 2]
    assert np.array_equal(decode_image(_image_msg("yuv422", uyvy), "mono8"), yuv[..., 0])
    with pytest.raises(ValueError, match="unsupported image encoding"):
        decode_image(_image_msg("32FC1", g.astype(np.float32)), "mono8")


def test_16_bit_frames_of_a_12_bit_camera_are_read_by_their_data_bits(tmp_path):
    """A 12-bit camera's frames in a 16-bit encoding (0..4095): the top byte, as cv_bridge and imread
    take it, is 0..15, nearly black; with the data bits given (camera_ingest.depth_bits) the top 8 of
    those are read, from bags and image folders alike, and values beyond them are white, not wrapped."""
    from vehicle_nlos.camera.base import to_8bit

    g = cv2.cvtColor(pattern_frames(1, H, W)[0], cv2.COLOR_BGR2GRAY)
    g12 = g.astype(np.uint16) << 4 | 0x9  # 12 bits of data, the low 4 below the 8 kept
    assert np.array_equal(decode_image(_image_msg("mono16", g12.astype("<u2")), "mono8", bits=12), g)
    assert np.array_equal(decode_image(_image_msg("mono16", g12.astype("<u2")), "mono8"), g >> 4)
    assert to_8bit(np.array([4095, 4096, 65535], np.uint16), 12).tolist() == [255, 255, 255]
    assert to_8bit(np.array([1023, 512], np.uint16), 10).tolist() == [255, 128]
    bag = write_bag(tmp_path / "bag", [g12] * 3, 30.0)
    folder = tmp_path / "png"
    folder.mkdir()
    for k in range(3):
        cv2.imwrite(str(folder / f"{k:03d}.png"), g12)
    for path, topic in ((bag, "/camera/image_raw"), (folder, None)):
        for bits, want in ((12, g), (16, g >> 4)):
            with source_for_path(path, topic=topic, fps=30.0, bits=bits) as src:
                assert np.array_equal(src.read().image, want), (path, bits)
        with source_for_path(path, topic=topic, fps=30.0, encoding="bgr8", bits=12) as src:
            assert np.array_equal(src.read().image, cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)), path
    with pytest.raises(SourceError, match="data bits 8: expected an integer 9-16"):
        source_for_path(folder, bits=8)


def test_a_topic_with_two_publishers_is_read_as_one_stream_and_said(tmp_path, caplog):
    """A ROS 1 bag keeps a connection per publisher (callerid): two cameras on one topic are interleaved
    in stamp order, which a replay cannot tell from one camera; the log says so."""
    import logging

    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    T = store.types
    img = np.full((H, W), 100, np.uint8)
    with Writer(tmp_path / "two.bag") as w:
        conns = [w.add_connection("/cam", "sensor_msgs/msg/Image", typestore=store, callerid=who)
                 for who in ("/a", "/b")]
        for k in range(4):
            t = 1_000_000_000 + k * 33_333_333
            stamp = T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9)
            msg = T["sensor_msgs/msg/Image"](header=T["std_msgs/msg/Header"](seq=k, stamp=stamp, frame_id="c"),
                                             height=H, width=W, encoding="mono8", is_bigendian=0, step=W,
                                             data=img.ravel())
            w.write(conns[k % 2], t, store.serialize_ros1(msg, "sensor_msgs/msg/Image"))
    with caplog.at_level(logging.WARNING), source_for_path(tmp_path / "two.bag", topic="/cam", fps=30.0) as src:
        seqs = [f.seq for f in iter(src.read, None)]
    assert seqs == [0, 1, 2, 3]
    said = [r.getMessage() for r in caplog.records if "connections" in r.getMessage()]
    assert len(said) == 1 and "/cam has 2 connections in the bag (/a, /b)" in said[0]
    caplog.clear()
    with caplog.at_level(logging.WARNING), source_for_path(write_bag(tmp_path / "one", [img] * 2, 30.0),
                                                           topic="/camera/image_raw", fps=30.0) as src:
        assert len(list(iter(src.read, None))) == 2
    assert not [r for r in caplog.records if "connections" in r.getMessage()]


def test_bag_errors_are_clear(tmp_path, frames):
    with pytest.raises(SourceError, match="no such bag"):
        source_for_path(tmp_path / "none.bag", topic="/camera/image_raw").open()
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"#ROSBAG V2.0\n" + b"\x00garbage" * 100)
    with pytest.raises(SourceError, match=r"junk\.bag: not a readable bag"):
        source_for_path(junk, topic="/camera/image_raw").open()
    bag = write_bag(tmp_path / "ok", frames[:3], FPS, storage="mcap")
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 9}\n")
    with pytest.raises(SourceError, match="not a readable bag"):
        source_for_path(bag, topic="/camera/image_raw").open()
    good = write_bag(tmp_path / "good", frames[:3], FPS, storage="sqlite3")
    with pytest.raises(SourceError, match=r"no topic '/front/image'.*image topics: /camera/image_raw") as err:
        source_for_path(good, topic="/front/image").open()
    assert err.value.key == "topic"  # a drive's error names its topic: key, not its video:
    with pytest.raises(SourceError, match="needs the image topic"):
        source_for_path(good)


def test_bag_topic_of_the_wrong_type(tmp_path):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    with Writer(tmp_path / "strings", version=9) as w:
        conn = w.add_connection("/camera/image_raw", "std_msgs/msg/String", typestore=store)
        w.write(conn, 1, store.serialize_cdr(store.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
    with pytest.raises(SourceError, match="has type std_msgs/msg/String"):
        source_for_path(tmp_path / "strings", topic="/camera/image_raw").open()


@pytest.mark.parametrize("storage, name", [("ros1", "REC.BAG"), ("ros1_mcap", "REC.MCAP"), ("mcap", "REC.MCAP"),
                                           ("sqlite3", "REC.DB3"), ("sqlite3", "folder.bag"),
                                           ("mcap", "folder.MCAP")])
def test_bag_suffixes_in_any_case_and_a_rosbag2_folder_whatever_its_name(tmp_path, frames, storage, name):
    """X.BAG, X.MCAP and X.DB3 passed the drive loader, then rosbags refused them ("Unrecognized storage format
    '.BAG'"): it picks its reader by the exact suffix. A rosbag2 folder named like a .bag file was opened as a ROS 1
    file. Each is read through its drive.yaml now."""
    if name.startswith("folder"):
        write_bag(tmp_path / name, frames[:5], FPS, storage=storage)
    elif storage in ("ros1", "ros1_mcap"):
        write_bag(tmp_path / name, frames[:5], FPS, storage=storage)
    else:  # the storage file of a rosbag2 folder, on its own
        folder = write_bag(tmp_path / "bag2", frames[:5], FPS, storage=storage)
        (file,) = folder.glob(f"*.{'db3' if storage == 'sqlite3' else 'mcap'}")
        file.rename(tmp_path / name)
    d = drive_format.load(_drive(tmp_path, name, "/camera/image_raw"))
    assert d.is_bag and kind_of_path(d.video) == "bag"
    out = read_all(source_for_drive(d, encoding="bgr8"))
    assert len(out) == 5 and all(f.valid for f in out)
    assert all(np.array_equal(f.image, ref) for f, ref in zip(out, frames))


def test_a_folder_is_a_bag_by_what_it_holds_not_by_its_name(tmp_path, frames):
    """A folder of images named ``frames.bag`` is an image folder (its suffix made it a bag, with no metadata.yaml
    to read); upper-case image and video suffixes are read as their lower-case ones."""
    write_images(tmp_path / "frames.bag", frames[:4], ext=".PNG")
    d = drive_format.load(_drive(tmp_path, "frames.bag"))
    assert not d.is_bag and kind_of_path(d.video) == "images" and drive_format.frame_count(d) == 4
    assert len(read_all(source_for_drive(d))) == 4
    write_video(tmp_path / "V.MP4", frames[:6], 15.0, "mp4v")
    d = drive_format.load(_drive(tmp_path, "V.MP4"))
    assert kind_of_path(d.video) == "video" and drive_format.frame_count(d) == 6
    for backend in ("pyav", "opencv"):
        out = read_all(source_class("video")(d.video, fps=d.fps, backend=backend))
        assert len(out) == 6 and all(f.valid for f in out)


# ---------------------------------------------------------------- drives and the registry

def _drive(tmp_path: Path, video: str, topic: str | None = None) -> Path:
    doc = {"format": 1, "video": video, "fps": 15.0,
           "corner": {"image_to_ground": [[0.01, 0, 0], [0, 0.01, 0], [0, 0, 1]]}}
    if topic:
        doc["topic"] = topic
    path = tmp_path / f"drive_{Path(video).stem}.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_source_for_drive_follows_video_and_topic(tmp_path, frames):
    write_video(tmp_path / "v.mp4", frames[:10], 15.0, "mp4v")
    write_images(tmp_path / "frames", frames[:10])
    write_bag(tmp_path / "b.bag", frames[:10], 15.0, storage="ros1", compressed=True)
    cases = [(_drive(tmp_path, "v.mp4"), "video"), (_drive(tmp_path, "frames"), "images"),
             (_drive(tmp_path, "b.bag", "/camera/image_raw"), "bag")]
    for path, name in cases:
        source = source_for_drive(drive_format.load(path))
        assert source.name == name
        out = read_all(source)
        assert len(out) == 10 and np.allclose([f.stamp for f in out], np.arange(10) / 15.0)


def test_registry_is_lazy_and_names_its_sources():
    code = ("import sys, vehicle_nlos.camera as c; c.source_class('images'); "
            "print(sorted(m for m in ('depthai', 'rosbags', 'av') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"  # no SDK imported until its source is used
    assert set(SOURCES) == {"depthai", "v4l2", "video", "images", "bag"}
    with pytest.raises(SourceError, match="unknown camera source 'gige'.*depthai, v4l2, video, images, bag"):
        source_class("gige")


def _one_drive_per_video_format() -> list[Path]:
    """The first committed sim drive of each video format (reading them all would cost ~20 s)."""
    picked: dict[str, Path] = {}
    for path in sorted((Path(__file__).resolve().parents[1] / "sim_data").glob("*/drive.yaml")):
        video = yaml.safe_load(path.read_text()).get("video", "")
        picked.setdefault(Path(str(video)).suffix, path)
    return list(picked.values())


SIM_DRIVES = _one_drive_per_video_format()


@pytest.mark.skipif(not SIM_DRIVES, reason="no committed drives in sim_data/")
@pytest.mark.parametrize("path", SIM_DRIVES, ids=lambda p: p.parent.name)
def test_committed_sim_drives_read_completely(path):
    import json

    drive = drive_format.load(path)
    truth = json.loads(drive.truth_path.read_text()) if drive.truth_path.exists() else None
    out = read_all(source_for_drive(drive))
    assert all(f.valid for f in out) and sum(f.dropped for f in out) == 0
    assert [f.stamp for f in out] == [k / drive.fps for k in range(len(out))]
    if truth is not None:
        assert len(out) == truth["frames"]
    if drive.camera.width:
        assert out[0].image.shape == (drive.camera.height, drive.camera.width)


def test_every_source_refuses_a_frame_of_another_size():
    """The graph is set up for the first frame's size: a later frame of another size (a video or a
    bag whose stream changes size) is an invalid frame with the reason, not a crash downstream."""
    from vehicle_nlos.camera.base import Frame, Source

    class Sizes(Source):
        name = "sizes"

        def __init__(self, shapes):
            super().__init__()
            self.shapes = list(shapes)

        def _open(self):
            pass

        def _read(self):
            if not self.shapes:
                return None
            k = 3 - len(self.shapes)
            return Frame(np.zeros(self.shapes.pop(0), np.uint8), k / 30, k)

        def _close(self):
            pass

    with Sizes([(360, 640), (180, 320), (360, 640)]) as src:
        frames = [src.read() for _ in range(3)]
    assert [f.valid for f in frames] == [True, False, True]
    assert "size 320x180 differs from the first frame's 640x360" in frames[1].error
    assert src.stats.invalid == 1 and src.stats.frames == 2


def test_a_truncated_recording_is_warned_about_and_ends_blind(tmp_path, caplog):
    """A recording cut short (a full disk, a killed recorder): the frames end before the container's
    own length, and that is said, not passed over; a last, missing frame at the container's last
    frame time makes the replay run on to it (blind: UNAVAILABLE) instead of ending early."""
    import logging

    from vehicle_nlos.camera.video import VideoSource
    from vehicle_nlos.camera.writers import pattern_frames, write_video

    path = write_video(tmp_path / "v.mkv", pattern_frames(90), 30.0, "h264")
    for cut in (False, True):
        if cut:
            data = path.read_bytes()
            path.write_bytes(data[: len(data) // 2])
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="vehicle_nlos.camera.video"), VideoSource(path, fps=30.0) as src:
            frames = list(iter(src.read, None))
        said = [r.getMessage() for r in caplog.records if "truncated" in r.getMessage()]
        if cut:
            assert 0 < len(frames) < 90 and len(said) == 1 and "lasts 3.00 s" in said[0]
            end = frames[-1]
            assert not end.valid and end.missing and end.seq == 89 and end.stamp == pytest.approx(89 / 30)
            assert not any(f.missing for f in frames[:-1])
        else:
            assert len(frames) == 90 and not said and not any(f.missing for f in frames)



def _set_display_matrix(path: Path, degrees: int) -> None:
    """Rewrite the (version 0) track header's matrix of an mp4: what a phone writes for a turned camera."""
    import struct

    data = bytearray(path.read_bytes())
    at = data.find(b"tkhd") + 4 + 4 + 4 * 5 + 8 + 8  # past version/flags, times, track, durations, layer...
    width, height = (v >> 16 for v in struct.unpack(">II", data[at + 36: at + 44]))
    one, minus = 0x00010000, 0xFFFF0000
    matrix = {90: [0, one, 0, minus, 0, 0, height << 16, 0, 0x40000000],
              180: [minus, 0, 0, 0, minus, 0, width << 16, height << 16, 0x40000000]}[degrees]
    data[at: at + 36] = struct.pack(">9I", *matrix)
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("degrees", [90, 180])
def test_a_video_with_a_display_rotation_is_decoded_as_opencv_shows_it(tmp_path, degrees):
    """drive-format.md: "whatever OpenCV's bundled FFmpeg decodes", and H is for the first frame as decoded:
    OpenCV applies the display matrix; the frames were taken as stored (a drive turned on its side)."""
    from vehicle_nlos.camera.video import VideoSource
    from vehicle_nlos.camera.writers import pattern_frames, write_video

    path = write_video(tmp_path / "v.mp4", pattern_frames(6), 30.0, "h264")
    _set_display_matrix(path, degrees)
    cap = cv2.VideoCapture(str(path))
    shown = []
    while (got := cap.read())[0]:
        shown.append(cv2.cvtColor(got[1], cv2.COLOR_BGR2GRAY))
    with VideoSource(path, fps=30.0) as src:
        frames = [f.image for f in iter(src.read, None)]
    assert len(frames) == len(shown) == 6 and frames[0].shape == shown[0].shape == ((160, 96) if degrees == 90
                                                                                   else (96, 160))
    def z(a):  # PyAV's mono8 is the stored luma (limited range), OpenCV's grey comes from full-range BGR
        return (a - a.mean()) / a.std()

    assert all(np.abs(z(a.astype(float)) - z(b.astype(float))).mean() < 0.1 for a, b in zip(frames, shown))


def test_a_run_of_invalid_frames_is_one_warning_and_a_count(caplog):
    """A damaged stretch (a broken GOP) logged a warning per frame (77 lines); now the first says
    why and the end of the run says how many."""
    import logging

    from vehicle_nlos.camera.base import Frame, Source

    class Damaged(Source):
        name = "damaged"

        def __init__(self):
            super().__init__()
            self.k = 0

        def _open(self):
            pass

        def _read(self):
            self.k += 1
            if self.k > 20:
                return None
            ok = not 5 <= self.k < 15
            return Frame(np.zeros((4, 4), np.uint8) if ok else None, self.k / 30, self.k, error=None if ok else "bad")

        def _close(self):
            pass

    with caplog.at_level(logging.WARNING, logger="vehicle_nlos.camera.damaged"), Damaged() as src:
        while src.read() is not None:
            pass
    said = [r.getMessage() for r in caplog.records]
    assert said == ["damaged: frame 5 invalid: bad", "damaged: 10 invalid frames in a row, up to frame 14"]


def test_a_float_image_of_counts_reads_white_and_says_so_once(tmp_path, caplog):
    """Floats are read with 1.0 as white (as a Radiance .hdr): a float TIFF holding counts (0-255, as some
    scientific tools write) saturates, and the log says why, once for the folder."""
    folder = tmp_path / "counts"
    folder.mkdir()
    for k in range(3):
        assert cv2.imwrite(str(folder / f"{k:03d}.tiff"), np.full((H, W), 120.0, np.float32))
    out = read_all(source_class("images")(folder))
    assert len(out) == 3 and all(f.valid and f.image.min() == 255 for f in out)
    warned = [r for r in caplog.records if "1.0 as white" in r.getMessage()]
    assert len(warned) == 1 and "000.tiff" in warned[0].getMessage()


def test_a_tiff_is_decoded_once_its_header_telling_floats_from_integers(tmp_path, monkeypatch):
    """The first directory's SampleFormat says whether a TIFF holds floats (read as stored, made 8-bit here)
    or integers (one imread in the source's encoding); a file this cannot parse is read both ways, as before."""
    from vehicle_nlos.camera import images

    kinds = {"f32.tiff": np.float32, "f64.tif": np.float64, "u16.tiff": np.uint16, "u8.tif": np.uint8}
    for name, dtype in kinds.items():
        for channels in (1, 3):
            path = tmp_path / f"{channels}{name}"
            assert cv2.imwrite(str(path), np.zeros((H, W, channels) if channels > 1 else (H, W), dtype))
            assert images.tiff_sample_format(path) == (3 if np.dtype(dtype).kind == "f" else 1), path.name
    (tmp_path / "junk.tif").write_bytes(b"not a tiff")
    assert images.tiff_sample_format(tmp_path / "junk.tif") is None
    calls = []
    real = cv2.imread
    monkeypatch.setattr(images.cv2, "imread", lambda *a: calls.append(a[1]) or real(*a))
    folder = tmp_path / "u16"
    folder.mkdir()
    for k in range(3):
        assert cv2.imwrite(str(folder / f"{k:03d}.tif"), np.full((H, W), 40000, np.uint16))
    out = read_all(source_class("images")(folder))
    assert len(out) == 3 and all(f.valid and f.image[0, 0] == 40000 >> 8 for f in out)
    assert calls == [cv2.IMREAD_GRAYSCALE] * 3  # one decode a frame, no read as stored first


def _moving_frames(n: int, h: int = 96, w: int = 160) -> list[np.ndarray]:
    """Smooth moving content with a per-frame marker: compresses into P and B frames."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    out = []
    for k in range(n):
        f = np.clip(120 + 60 * np.sin((xx + 3 * k) / 9.0) * np.cos((yy - k) / 7.0), 16, 235).astype(np.uint8)
        f[:8, :8] = 20 + (k * 7) % 200
        out.append(f)
    return out


def _h264(path: Path, frames: list[np.ndarray], *, gop: int = 12, bframes: bool = True, audio_s: float = 0.0) -> Path:
    """H.264 (crf 18, B-frames unless told) at 30 fps, frame k at pts k (time base 1/30); with ``audio_s``,
    an AAC track of that length as well."""
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        s.codec_context.gop_size = gop
        s.options = {"crf": "18", **({} if bframes else {"x264-params": "bframes=0"})}
        a = c.add_stream("aac", rate=48000) if audio_s else None
        for k, f in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(f, format="gray").reformat(format="yuv420p")
            vf.pts, vf.time_base = k, Fraction(1, 30)
            for p in s.encode(vf):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
        if a is not None:
            n = int(audio_s * 48000)
            for pos in range(0, n, 1024):
                af = av.AudioFrame.from_ndarray(np.zeros((1, min(1024, n - pos)), np.float32), format="fltp",
                                                layout="mono")
                af.sample_rate, af.pts, af.time_base = 48000, pos, Fraction(1, 48000)
                for p in a.encode(af):
                    c.mux(p)
            for p in a.encode():
                c.mux(p)
    return path


def _decoded(path: Path) -> list:
    with source_for_path(path, fps=30.0) as src:
        return list(iter(src.read, None))


def test_a_damaged_packet_of_a_b_frame_stream_never_gives_a_wrong_frame(tmp_path):
    """One damaged packet of an ordinary H.264 (B-frames, GOP 12): frames came out valid but wrong. The error
    and the frame the decoder output for it were matched by float times computed two ways (11776 * 1/15360 is
    not 11776/15360), so every later frame was numbered one late; and B-frames shown before a damaged P-frame,
    decoded after it and from it, were valid. Now, where the decoder reports the damage, every valid frame is
    the clean decode's frame of its number (a B-frame's damage it does not see at all cannot be told)."""
    import shutil

    clean = _h264(tmp_path / "clean.mp4", _moving_frames(48))
    good = {f.seq: f.image for f in _decoded(clean)}
    assert sorted(good) == list(range(48))
    reported = 0
    for packet in range(1, 26):  # each of the first two GOPs' packets in turn (decode order)
        damaged = tmp_path / f"damaged{packet}.mp4"
        shutil.copy(clean, damaged)
        damage_packet(damaged, packet, seed=packet)
        out = _decoded(damaged)
        assert [f.seq for f in out] == sorted(f.seq for f in out) and all(0 <= f.seq < 48 for f in out), packet
        if all(f.valid for f in out):  # damage the decoder did not see (it happens: no checksum in H.264)
            continue
        reported += 1
        wrong = [f.seq for f in out if f.valid and not np.array_equal(f.image, good[f.seq])]
        assert not wrong, (packet, wrong)
    assert reported >= 20


def test_a_recording_cut_mid_gop_numbers_its_frames_from_the_streams_start(tmp_path):
    """A recording that begins mid-GOP (its first packet is source frame 5, a P-frame; stamps kept): the first
    frame that decodes, the key frame 12, was published as frame 0 at 0 s, and every frame 7 early. The file's
    frame 0 is its first packet: frames 0-6 undecodable, a gap (dropped), the key frame 7."""
    src = _h264(tmp_path / "src.mkv", _moving_frames(48), bframes=False)
    good = {f.seq: f.image for f in _decoded(src)}
    cut = tmp_path / "cut.mkv"
    with av.open(str(src)) as i, av.open(str(cut), "w") as o:
        stream = o.add_stream_from_template(i.streams.video[0])
        for n, pk in enumerate(i.demux(i.streams.video[0])):
            if pk.size and n >= 5:
                pk.stream = stream
                o.mux(pk)
    first = next(f for f in _decoded(cut) if f.valid)
    assert (first.seq, first.dropped) == (7, 7) and first.stamp == pytest.approx(7 / 30)
    assert np.array_equal(first.image, good[12])


def test_an_audio_track_longer_than_the_video_is_not_a_truncated_video(tmp_path):
    """The container's length is its longest stream's: a whole 1 s video beside 3 s of audio was taken as cut
    short, and the replay went on blind (NO_FRAMES) for 2 s more."""
    out = _decoded(_h264(tmp_path / "av.mp4", _moving_frames(30), audio_s=3.0))
    assert [f.seq for f in out] == list(range(30)) and all(f.valid for f in out)


def test_hidden_files_are_not_frames_and_a_broken_entry_keeps_its_slot(tmp_path):
    """A folder copied from a Mac has ``._NNNN.png`` beside each frame; each was read as a frame (unreadable,
    one frame time), and a dangling symlink was left out: either way every later frame came at the wrong
    time. Hidden files are not frames; a broken entry is an invalid frame in its place."""
    g = cv2.cvtColor(pattern_frames(4, H, W)[0], cv2.COLOR_BGR2GRAY)
    for k in (0, 1, 3):
        cv2.imwrite(str(tmp_path / f"{k:04d}.png"), (g // (k + 1)).astype(np.uint8))
        (tmp_path / f"._{k:04d}.png").write_bytes(b"\0\5\26\7 AppleDouble")
    (tmp_path / "0002.tif").symlink_to(tmp_path / "gone.tif")
    with source_for_path(tmp_path, fps=10.0) as src:
        out = list(iter(src.read, None))
    assert [(f.seq, f.valid) for f in out] == [(0, True), (1, True), (2, False), (3, True)]
    assert np.array_equal(out[3].image, g // 4) and out[3].stamp == pytest.approx(0.3)
