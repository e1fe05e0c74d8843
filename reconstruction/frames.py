"""Frames from a drive: a video file or an image folder, with a target rate and blur rejection.

A drive is read into :class:`Candidate` frames (time, sharpness, and how to get the pixels);
:func:`select_frames` keeps the sharpest frame in each ``1 / fps`` window (when times are known)
and then drops frames much blurrier than their neighbours. Problems are reported as
:class:`FrameSourceError` (fatal, names the file) or as :class:`Skipped` entries (a file that
was left out, and why).
"""

from __future__ import annotations

import hashlib
import io
import re
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv", ".3gp")
#: In a sequence folder (7-Scenes / SUN3D / the demo drive) only ``*.color.*`` files are frames.
_COLOR_MARK = ".color."
_SHARPNESS_WIDTH = 320


class FrameSourceError(ValueError):
    """The drive cannot be read; the message names the file and the problem."""


@dataclass(frozen=True)
class Skipped:
    """A file or frame left out of the drive."""

    name: str
    reason: str


@dataclass
class Candidate:
    """One frame of a drive before selection."""

    name: str  #: file name in the folder, or ``VIDEO@frame N``
    time_s: float | None  #: seconds from the start, None when unknown
    sharpness: float  #: variance of the Laplacian of the grey image at 320 px width
    width: int
    height: int
    #: For images: the source file, copied as-is. For videos: the decoded BGR frame.
    path: Path | None = None
    pixels: np.ndarray | None = None
    digest: str = ""  #: of the decoded pixels (:func:`pixel_digest`): the same image, the same digest


def sharpness(image_bgr: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image, resized to 320 px width (resolution-fair)."""
    grey = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY) if image_bgr.ndim == 3 else image_bgr
    scale = _SHARPNESS_WIDTH / grey.shape[1]
    if scale < 1:
        grey = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def pixel_digest(image: np.ndarray) -> str:
    """A hash of an image's decoded pixels and shape (two files of one image agree)."""
    return hashlib.blake2b(np.ascontiguousarray(image).tobytes() + repr(image.shape).encode(),
                           digest_size=16).hexdigest()


def _natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


#: Frames are at least this many pixels on each side (SIFT and the perception need some).
MIN_SIDE_PX = 32
#: The most pixels of a frame (a 4K video frame is 8.3 M, a phone's photo 12-50 M).
MAX_PIXELS = 100_000_000


def decode_image(path: Path) -> np.ndarray:
    """Read an image file as BGR uint8 (H, W, 3).

    Raises:
        FrameSourceError: unreadable, not an image, a truncated JPEG (OpenCV would silently
            fill the missing part with grey), or smaller than ``MIN_SIDE_PX`` on a side.
    """
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FrameSourceError(f"{path}: cannot read file: {exc.strerror}") from exc
    if not data:
        raise FrameSourceError(f"{path}: empty file")
    size = _header_size(path, data)
    if size is not None and size[0] * size[1] > MAX_PIXELS:
        raise FrameSourceError(f"{path}: too large to map: {size[0]}x{size[1]} pixels (at most "
                               f"{MAX_PIXELS / 1e6:.0f} megapixels; resize the frames)")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise FrameSourceError(f"{path}: cannot decode image (corrupt, or not an image despite its name)")
    if data[:2] == b"\xff\xd8" and b"\xff\xd9" not in data[-64:]:
        raise FrameSourceError(f"{path}: truncated JPEG (no end-of-image marker)")
    if min(image.shape[:2]) < MIN_SIDE_PX:
        raise FrameSourceError(f"{path}: too small to map: {image.shape[1]}x{image.shape[0]} pixels "
                               f"(at least {MIN_SIDE_PX} on each side)")
    return image


def _header_size(path: Path, data: bytes) -> tuple[int, int] | None:
    """(width, height) from the image's header, without decoding its pixels (None: no header
    Pillow knows; OpenCV then says whether it is an image).

    Raises:
        FrameSourceError: so large that Pillow refuses to open it (a decompression bomb).
    """
    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # judged here, by MAX_PIXELS
            with Image.open(io.BytesIO(data)) as im:
                return im.size
    except Image.DecompressionBombError:  # Pillow's own, larger limit
        raise FrameSourceError(f"{path}: too large to map: more than {MAX_PIXELS / 1e6:.0f} megapixels "
                               "(resize the frames)") from None
    except (UnidentifiedImageError, OSError, ValueError):
        return None


def read_timestamps(folder: Path) -> dict[str, float]:
    """``timestamps.txt`` in an image folder: lines ``NAME SECONDS`` (``#`` comments allowed)."""
    path = folder / "timestamps.txt"
    if not path.exists():
        return {}
    out = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            out[parts[0]] = float(parts[1])
        except (IndexError, ValueError) as exc:
            raise FrameSourceError(f"{path}:{n}: expected 'NAME SECONDS', got {line!r}") from exc
    return out


def scan_image_folder(folder: Path, progress: Callable[[int], None] | None = None
                      ) -> tuple[list[Candidate], list[Skipped]]:
    """Decode every image of a folder (natural sort order) into candidates.

    Files that are not images, and images that do not decode, are skipped with a reason. A
    sequence folder (files named ``*.color.*``) contributes only its colour frames.

    Raises:
        FrameSourceError: no image at all, or images of more than one size.
    """
    files = sorted((p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")),
                   key=lambda p: _natural_key(p.name))
    if not files:
        raise FrameSourceError(f"{folder}: the folder is empty")
    sequence = any(_COLOR_MARK in p.name for p in files)
    times = read_timestamps(folder)
    candidates, skipped = [], []
    for p in files:
        if sequence and _COLOR_MARK not in p.name:
            continue  # depth, poses, labels of a sequence folder: not frames
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            if p.name != "timestamps.txt":
                skipped.append(Skipped(p.name, f"not an image file ({p.suffix or 'no suffix'})"))
            continue
        try:
            image = decode_image(p)
        except FrameSourceError as exc:
            skipped.append(Skipped(p.name, str(exc).split(": ", 1)[1]))
            continue
        candidates.append(Candidate(p.name, times.get(p.name), sharpness(image), image.shape[1], image.shape[0],
                                    path=p, digest=pixel_digest(image)))
        if progress:
            progress(1)
    if not candidates:
        detail = f" ({len(skipped)} files skipped: {skipped[0].name}: {skipped[0].reason} ...)" if skipped else ""
        raise FrameSourceError(f"{folder}: no readable images{detail}")
    _check_one_size(folder, candidates)
    if times and any(c.time_s is None for c in candidates):
        missing = [c.name for c in candidates if c.time_s is None]
        raise FrameSourceError(f"{folder / 'timestamps.txt'}: no time for {len(missing)} images (e.g. {missing[0]})")
    return candidates, skipped


def _check_one_size(folder: Path, candidates: list[Candidate]) -> None:
    sizes: dict[tuple[int, int], list[str]] = {}
    for c in candidates:
        sizes.setdefault((c.width, c.height), []).append(c.name)
    if len(sizes) > 1:
        parts = [f"{len(names)} are {w}x{h} (e.g. {names[0]})"
                 for (w, h), names in sorted(sizes.items(), key=lambda kv: -len(kv[1]))]
        raise FrameSourceError(
            f"{folder}: images of different sizes: {'; '.join(parts)}. A drive comes from one camera: move the "
            f"odd images out, or ingest them as another version")


#: A video that decodes fewer than this share of the frames its container announces ends early.
VIDEO_ENDS_EARLY = 0.95


def scan_video(path: Path, fps: float, skipped: list[Skipped],
               progress: Callable[[int], None] | None = None) -> Iterator[Candidate]:
    """Decode a video and yield the sharpest frame of each ``1 / fps`` window as it closes.

    Only one window's best frame is held in memory, so the caller can write each yielded
    frame to disk and drop it. Notes (e.g. a missing frame rate) are appended to ``skipped``.

    Raises:
        FrameSourceError: the file does not open or no frame decodes.
    """
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise FrameSourceError(f"{path}: cannot open video (not a video, or a format OpenCV cannot decode)")
    video_fps = cap.get(cv2.CAP_PROP_FPS)
    if not video_fps or not np.isfinite(video_fps) or video_fps <= 0:
        video_fps = 30.0
        skipped.append(Skipped(path.name, "the video has no frame rate; assumed 30 fps for timestamps"))
    window = max(1, int(round(video_fps / fps))) if fps > 0 else 1
    announced = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)  # the container's word (0: it says none)
    best: Candidate | None = None
    decoded = 0
    try:
        for n, frame in enumerate(_read_frames(cap)):
            decoded = n + 1
            if best is not None and n % window == 0:
                yield best
                best = None
            s = sharpness(frame)
            if best is None or s > best.sharpness:
                best = Candidate(f"{path.name}@frame {n}", n / video_fps, s, frame.shape[1], frame.shape[0],
                                 pixels=frame, digest=pixel_digest(frame))
            if progress:
                progress(1)
    finally:
        cap.release()
    if best is None:
        raise FrameSourceError(f"{path}: no frame could be decoded (corrupt video or unsupported codec)")
    if announced > 0 and decoded < VIDEO_ENDS_EARLY * announced:
        skipped.append(Skipped(path.name, f"the video ends early: {decoded} of the {announced} frames its header "
                                          f"announces decoded ({decoded / video_fps:.1f} of {announced / video_fps:.1f} s;"
                                          " a truncated or damaged file?)"))
    yield best


def _read_frames(cap: cv2.VideoCapture) -> Iterator[np.ndarray]:
    while True:
        ok, frame = cap.read()
        if not ok:
            return
        yield frame


def video_frame_count(path: Path) -> int | None:
    """Frame count from the container (for a progress bar; may be missing or approximate)."""
    cap = cv2.VideoCapture(str(path))
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    finally:
        cap.release()
    return n if n > 0 else None


def subsample_by_time(candidates: list[Candidate], fps: float) -> list[Candidate]:
    """Keep the sharpest candidate per ``1 / fps`` window of time (all when times are unknown)."""
    if fps <= 0 or any(c.time_s is None for c in candidates):
        return candidates
    best: dict[int, Candidate] = {}
    for c in candidates:
        key = int(np.floor(c.time_s * fps + 1e-9))
        if key not in best or c.sharpness > best[key].sharpness:
            best[key] = c
    return [best[k] for k in sorted(best)]


def reject_duplicates(candidates: list[Candidate]) -> tuple[list[Candidate], list[Skipped]]:
    """Drop frames whose pixels are those of an earlier frame kept (a copied file, a video that
    repeats frames): the same image twice has no motion between its copies for SfM to use."""
    first: dict[str, str] = {}
    kept, skipped = [], []
    for c in candidates:
        if c.digest and c.digest in first:
            skipped.append(Skipped(c.name, f"the same image as {first[c.digest]} (a duplicate frame)"))
        else:
            first.setdefault(c.digest, c.name)
            kept.append(c)
    return kept, skipped


def reject_blurred(candidates: list[Candidate], ratio: float, window: int = 9) -> tuple[list[Candidate], list[Skipped]]:
    """Drop frames whose sharpness is below ``ratio`` x the median of their ``window`` neighbours.

    A relative test: a frame of a plain wall is not blurred just because it has little texture,
    but a frame much softer than the frames around it is motion blur. ``ratio`` 0 keeps all.
    """
    if ratio <= 0 or len(candidates) < 3:
        return candidates, []
    s = np.array([c.sharpness for c in candidates])
    half = window // 2
    kept, skipped = [], []
    for i, c in enumerate(candidates):
        neighbours = np.delete(s[max(0, i - half): i + half + 1], min(i, half))
        local = float(np.median(neighbours))
        if local > 0 and c.sharpness < ratio * local:
            skipped.append(Skipped(c.name, f"blurred: sharpness {c.sharpness:.0f} < {ratio:g} x {local:.0f} "
                                           f"(median of its neighbours)"))
        else:
            kept.append(c)
    return kept, skipped
