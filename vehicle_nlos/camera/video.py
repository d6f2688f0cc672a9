"""Video files: PyAV (FFmpeg) decoding with per-frame error reporting; OpenCV as a fallback.

PyAV is the default because it tells us what OpenCV hides: a packet the
decoder rejects (``InvalidDataError``) or a frame it had to conceal
(``is_corrupt``) becomes an invalid frame instead of a silently smeared one,
and container timestamps reveal frames missing from the file. It also hands
out the decoder's Y plane, which is the mono8 image for free (no colour
conversion). A limited-range ("TV", 16-235) Y plane, what most recorders and
H.264 encoders store unless they say full range (``yuvj`` formats, colour range
JPEG), is stretched to 0-255 by a table, as FFmpeg's conversion to grey or BGR
stretches it (`LIMITED_TO_FULL`): a drive's grey levels then do not depend on
its container, on mono8 or bgr8, or on the OpenCV fallback, and match image
folders and bags.

``threads`` > 1 (0: as many as useful) decode slices of one frame in
parallel; the default is 1 because the files at hand hold one slice per
frame (bench/decode.py shows no gain, only thread overhead). Frame threading
is never used: it reports a decode error on a later packet, i.e. on the
wrong frame. ``err_detect`` is passed to FFmpeg; the default includes
``explode`` so that a damaged packet is an error even where the decoder
could conceal it (MJPG). Frames predicted from a damaged one are invalid up
to the next key frame (mp4v, FFV1 and H.264 with GOPs propagate damage
silently otherwise). Files PyAV cannot open are tried with OpenCV's FFmpeg
(no per-frame error detail there). A frame's display matrix (a phone held
upright stores its video sideways and says so) is applied, as OpenCV does by
default: the drive's ``image_to_ground`` is for the frame as shown.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np

from vehicle_nlos.camera.base import Frame, NominalClock, Source
from vehicle_nlos.errors import SourceError

# 8-bit formats whose plane 0 is the full-resolution luma (Y) plane.
_PLANAR_Y = frozenset({"gray", "yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p",
                       "yuv440p", "yuvj440p", "yuv411p", "yuv410p", "nv12", "nv21", "nv16", "nv24"})
DEFAULT_ERR_DETECT = "crccheck+bitstream+buffer+explode"
_FULL_RANGE = 2  # AVColorRange AVCOL_RANGE_JPEG; 0 unspecified and 1 MPEG are limited for YUV, as in FFmpeg
# limited-range luma (16 black, 235 white) to full range, rounded and clipped, as FFmpeg's conversion does
LIMITED_TO_FULL = np.clip(np.rint((np.arange(256) - 16) * 255 / 219), 0, 255).astype(np.uint8)
_REORDER = 8  # decoded frames held back to put decode errors in presentation order


def limited_range(pix_fmt: str, color_range: int) -> bool:
    """A Y plane of ``pix_fmt`` stored in limited range (16-235): YUV that does not say full range."""
    return pix_fmt != "gray" and not pix_fmt.startswith("yuvj") and color_range != _FULL_RANGE


def file_is_limited_range(path: str | Path) -> bool | None:
    """Whether the first video stream of ``path`` stores a limited-range Y plane (`limited_range` of its
    codec's pixel format and colour range); None if PyAV cannot tell (not a video it opens)."""
    import av

    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                return None
            ctx = container.streams.video[0].codec_context
            return limited_range(ctx.pix_fmt or "", int(ctx.color_range or 0))
    except av.error.FFmpegError:
        return None


def _video_end(container, stream) -> float | None:
    """Container time (s) at which the video stream ends, as its container says; None if unknown.

    The video stream's own length where the container keeps one (mp4, mov: a longer audio track must not make
    a complete video look truncated), else Matroska's per-track DURATION tag (FFmpeg writes the track's end
    time), else the container's length (the longest stream), from its start."""
    if stream.duration and stream.start_time is not None:
        return float((stream.start_time + stream.duration) * stream.time_base)
    tag = (stream.metadata or {}).get("DURATION")
    if tag:
        try:
            h, m, sec = tag.split(":")
            return int(h) * 3600 + int(m) * 60 + float(sec)
        except ValueError:
            pass
    if container.duration:
        import av

        return container.duration / av.time_base
    return None


class VideoSource(Source):
    """A video file (mp4, mkv, avi, ...) decoded frame by frame."""

    name = "video"

    def __init__(self, path: str | Path, *, encoding: str = "mono8", fps: float | None = None,
                 clock: str = "fps", backend: str = "auto", err_detect: str = DEFAULT_ERR_DETECT,
                 threads: int = 1) -> None:
        super().__init__(encoding=encoding)
        if backend not in ("auto", "pyav", "opencv"):
            raise SourceError(f"video: unsupported backend {backend!r} (expected auto, pyav or opencv)")
        self.path = Path(path)
        self.fps = fps
        self.clock_mode = clock
        self.backend = backend
        self.err_detect = err_detect
        self.threads = threads
        self._frames: Iterator[Frame] | None = None
        self._closer: Callable[[], None] | None = None  # closes the container / capture

    def describe(self) -> str:
        return str(self.path)

    def _open(self) -> None:
        if not self.path.is_file():
            raise SourceError(f"{self.path}: no such video file")
        if self.backend in ("auto", "pyav"):
            try:
                self._frames = self._open_pyav()
                return
            except SourceError:
                if self.backend == "pyav":
                    raise
        self._frames = self._open_opencv()

    def _read(self) -> Frame | None:
        assert self._frames is not None
        return next(self._frames, None)

    def _close(self) -> None:
        if self._closer is not None:
            self._closer()
        self._closer = None
        self._frames = None

    # ------------------------------------------------------------------ PyAV

    def _open_pyav(self) -> Iterator[Frame]:
        import av

        try:
            container = av.open(str(self.path))
        except av.error.FFmpegError as exc:
            raise SourceError(f"{self.path}: not a readable video: {exc}") from None
        if not container.streams.video:
            container.close()
            raise SourceError(f"{self.path}: the file has no video stream")
        stream = container.streams.video[0]
        ctx = stream.codec_context
        if self.err_detect:
            ctx.options = {"err_detect": self.err_detect}
        if self.threads != 1:  # slices of one frame in parallel; never frame threads, which
            ctx.thread_type = "SLICE"  # report a decode error on a later packet (the wrong frame)
            ctx.thread_count = self.threads
        nominal = stream.guessed_rate or stream.average_rate  # r_frame_rate: gaps do not lower it
        own = float(nominal) if nominal else 0.0
        rate = self.fps or own
        if not rate > 0:
            container.close()
            raise SourceError(f"{self.path}: the container has no frame rate; give fps")
        self._closer = container.close
        return self._pyav_frames(container, stream, self._clock(rate, own))

    def _clock(self, rate: float, own: float) -> NominalClock:
        """The frame clock; if the given fps contradicts the container's, frames are just counted."""
        clock = NominalClock(rate, self.clock_mode)
        if own > 0 and abs(own - rate) > 0.01 * rate and self.clock_mode == "fps":
            self.log.warning("%s: the container says %.3f fps, not %.3f: frame k is at k / %.3f and the "
                             "container's timestamps are ignored (no drop detection)", self.path, own, rate, rate)
            clock.use_times = False
        return clock

    def _pyav_frames(self, container, stream, clock: NominalClock) -> Iterator[Frame]:
        """Frames in presentation order; rejected packets become invalid frames in their place.

        Decoders reorder (B-frames) and report a bad packet when it is sent, not
        when its frame would have been shown, so decoded frames and errors go
        through a small heap keyed by time and leave it in order, ``_REORDER``
        items late. An error and a frame at the same time are one invalid frame.
        After a damaged frame every frame up to the next key frame is invalid
        too: it is predicted from the damage (many decoders cannot tell). That
        holds in decode order as well: a B-frame shown before a damaged P-frame
        is decoded after it and predicted from it, so every frame of a packet
        sent after a rejected one (up to the next key packet) is invalid too.
        Frame numbers count from the stream's start time, not from the first
        frame that decodes: a first frame the decoder rejects or drops (a cut
        mid-GOP) is a gap there, not a shift of every later frame.
        """
        import av

        time_base = stream.time_base

        def seconds(pts: int) -> float:  # exactly as PyAV's frame.time: an error and its frame compare equal
            return float(pts * time_base)

        # keyed by the integer pts (in the stream's time base), never by a float time: 11776 * (1/15360) and
        # 11776/15360 differ in the last bit, and a frame the decoder output for a rejected packet came out
        # as one more frame, every later frame one number (one frame time) late
        pending: list[tuple[float, int, int, object]] = []  # (pts, 0=error/1=frame, tiebreak, item)
        counter = 0
        last_t = -math.inf  # of the last frame decoded
        last_error_pts: int | None = None
        tainted = False  # a frame was damaged and no key frame has come since
        decode_tainted = False  # a packet was rejected and no key packet has been sent since (decode order)
        tainted_pts: set[int] = set()  # pts of packets sent while decode_tainted: predicted from the damage
        if stream.start_time is not None:  # frame 0 is the stream's first time, decodable or not
            clock.origin(seconds(stream.start_time))

        def push(pts: int | None, kind: int, item: object) -> None:
            nonlocal counter
            counter += 1
            heapq.heappush(pending, (pts if pts is not None else math.inf, kind, counter, item))

        def release(keep: int) -> Iterator[Frame]:
            nonlocal last_error_pts, tainted
            while len(pending) > keep:
                pts, kind, _, item = heapq.heappop(pending)
                pts = None if pts == math.inf else pts
                if kind == 1 and pts is not None and pts == last_error_pts:
                    continue  # the decoder output something for a packet it rejected
                seq, stamp, dropped = clock.next(None if pts is None else seconds(pts))
                if kind == 1 and item.key_frame:
                    tainted = False
                if kind == 0:
                    last_error_pts, tainted = pts, True
                    yield Frame(None, stamp, seq, dropped, str(item))
                elif item.is_corrupt:
                    tainted = True
                    yield Frame(None, stamp, seq, dropped, "decoder reported a corrupt frame")
                elif pts is not None and pts in tainted_pts:
                    tainted_pts.discard(pts)
                    yield Frame(None, stamp, seq, dropped, "decoded after a damaged frame it may be predicted "
                                "from (up to the next key frame)")
                elif tainted:
                    yield Frame(None, stamp, seq, dropped, "predicted from a damaged frame (up to the next key frame)")
                else:
                    yield Frame(self._pyav_image(item), stamp, seq, dropped)

        try:
            for packet in container.demux(stream):
                if packet.is_keyframe:
                    decode_tainted = False
                elif decode_tainted and packet.pts is not None:
                    tainted_pts.add(packet.pts)
                try:
                    for vf in packet.decode():
                        push(vf.pts, 1, vf)
                        if vf.pts is not None:
                            last_t = max(last_t, seconds(vf.pts))
                except av.error.FFmpegError as exc:
                    decode_tainted = packet.size > 0
                    if packet.pts is not None:
                        push(packet.pts, 0, f"decode error: {exc}")
                yield from release(_REORDER)
        except av.error.FFmpegError as exc:  # the container itself is damaged: stop there
            yield from release(0)
            seq, stamp, dropped = clock.next(None)
            yield Frame(None, stamp, seq, dropped, f"container error, end of readable stream: {exc}")
            return
        yield from release(0)
        end = _video_end(container, stream)
        if end is not None and clock.t0 is not None and last_t + 2.0 / clock.fps < end:
            # a recording cut short: the frames simply end
            yield self._missing_until(clock, end - clock.t0, f"the recording ends at {last_t - clock.t0:.2f} s, "
                                      f"its container says it lasts {end - clock.t0:.2f} s (truncated)")

    @staticmethod
    def _missing_until(clock: NominalClock, length: float, reason: str) -> Frame:
        """A placeholder at the last frame time the container promised: the camera was blind from where the
        frames end, as a live camera that stopped would be (the replay's clock runs on to it, and the alerts
        say UNAVAILABLE instead of ending on whatever the last frame said)."""
        seq, stamp, dropped = clock.skip_to(length - 1.0 / clock.fps)
        return Frame(None, stamp, seq, dropped, reason, missing=True)

    def _pyav_image(self, vf) -> np.ndarray:
        if self.encoding == "bgr8":
            image = vf.to_ndarray(format="bgr24")
        elif vf.format.name in _PLANAR_Y:
            plane = vf.planes[0]
            image = np.frombuffer(plane, np.uint8).reshape(vf.height, plane.line_size)[:, : vf.width]
            if limited_range(vf.format.name, vf.color_range):
                image = cv2.LUT(np.ascontiguousarray(image), LIMITED_TO_FULL)
        else:
            image = vf.to_ndarray(format="gray")
        turns = round(vf.rotation / 90) % 4  # the display matrix (a phone's portrait video), as OpenCV applies it
        if turns:
            image = np.rot90(image, turns)
        return np.ascontiguousarray(image)  # padded rows come back as a strided view: a copy only then

    # ---------------------------------------------------------------- OpenCV

    def _open_opencv(self) -> Iterator[Frame]:
        cap = cv2.VideoCapture(str(self.path), cv2.CAP_FFMPEG)
        if not cap.isOpened():
            raise SourceError(f"{self.path}: not a readable video (neither PyAV nor OpenCV can open it)")
        rate = self.fps or cap.get(cv2.CAP_PROP_FPS)
        if not rate > 0:
            cap.release()
            raise SourceError(f"{self.path}: the container has no frame rate; give fps")
        self._closer = cap.release
        return self._opencv_frames(cap, self._clock(rate, cap.get(cv2.CAP_PROP_FPS)))

    def _opencv_frames(self, cap: cv2.VideoCapture, clock: NominalClock) -> Iterator[Frame]:
        """OpenCV cannot say why a frame failed: a failed read before the known end is invalid."""
        total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        position = failures = 0
        while True:
            ok, img = cap.read()
            position += 1
            if ok:
                failures = 0
                seq, stamp, dropped = clock.next(cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0)
                if self.encoding == "mono8":
                    img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
                yield Frame(img, stamp, seq, dropped)
                continue
            failures += 1
            if position >= total or failures > 3:  # the end, or nothing more can be read
                if position < total:
                    yield self._missing_until(clock, total / clock.fps, f"nothing more can be read after frame "
                                              f"{position - failures} of the {total} the container says it has")
                return
            seq, stamp, dropped = clock.next(None)
            yield Frame(None, stamp, seq, dropped, "OpenCV could not decode the frame")
