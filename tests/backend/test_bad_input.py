"""Bad input a user will give: each ends in one clear ``error:`` line or is handled, and nothing
stored before is harmed (issue 25 item 6; the ingest cases of corrupt, empty, truncated, tiny and
duplicate files are in test_ingest.py, an older store in test_store.py)."""

from __future__ import annotations

import re
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from backend.cli import main
from backend.workspace import Workspace
from reconstruction.frames import decode_image


def _png_header_only(path: Path, width: int, height: int) -> None:
    """A PNG that says it is ``width`` x ``height`` (8-bit RGB) and holds no pixel data."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
                     + chunk(b"IEND", b""))


def _texture(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.resize((rng.random((30, 40, 3)) * 255).astype(np.uint8), (320, 240), interpolation=cv2.INTER_NEAREST)


def _frames(ws: Path) -> list[tuple]:
    with Workspace(ws).store().reader() as con:
        return con.execute("SELECT source_name, width, height FROM frames ORDER BY idx").fetchall()


def test_grey_and_16_bit_frames_are_read_as_colour_8_bit(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for i in range(2):
        cv2.imwrite(str(src / f"g{i}.png"), cv2.cvtColor(_texture(i), cv2.COLOR_BGR2GRAY))
        cv2.imwrite(str(src / f"h{i}.png"), _texture(10 + i).astype(np.uint16) * 257)
    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "ingest", "s", "v1", str(src)]) == 0
    assert _frames(ws) == [("g0.png", 320, 240), ("g1.png", 320, 240), ("h0.png", 320, 240), ("h1.png", 320, 240)]
    for name in ("g0.png", "h1.png"):
        img = decode_image(src / name)
        assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    assert np.array_equal(decode_image(src / "h1.png"), _texture(11))  # 16 bits scaled down, not clipped


def test_a_huge_image_is_refused_from_its_header_before_it_is_decoded(tmp_path, capsys):
    src = tmp_path / "src"
    src.mkdir()
    for i in range(3):
        cv2.imwrite(str(src / f"{i}.png"), _texture(i))
    _png_header_only(src / "3.png", 20000, 20000)  # 1.2 GB of pixels, if decoded
    _png_header_only(src / "4.png", 12000, 9000)  # past mapreview's limit, inside Pillow's
    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "ingest", "s", "v1", str(src)]) == 0
    err = capsys.readouterr().err
    assert "skipped 3.png: too large to map: more than 100 megapixels (resize the frames)" in err
    assert "skipped 4.png: too large to map: 12000x9000 pixels (at most 100 megapixels; resize the frames)" in err
    assert [f[0] for f in _frames(ws)] == ["0.png", "1.png", "2.png"]


def test_a_workspace_that_cannot_be_made_is_named_not_a_traceback(tmp_path, capsys):
    src = tmp_path / "src"
    src.mkdir()
    for i in range(3):
        cv2.imwrite(str(src / f"{i}.png"), _texture(i))
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    for ws in ("/proc/mapreview-ws", str(blocker / "ws")):  # a read-only file system; a file in the way
        assert main(["--workspace", ws, "ingest", "s", "v1", str(src)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: {Path(ws).parent}: cannot create the workspace folder") and "Traceback" not in err


def test_frames_without_texture_end_in_a_pose_error_that_says_so(tmp_path, capfd):
    src = tmp_path / "src"
    src.mkdir()
    for i in range(6):  # a white wall filmed from a standing robot: nothing to match
        cv2.imwrite(str(src / f"{i}.png"), np.full((240, 320, 3), 200 + i, np.uint8))
    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "ingest", "s", "v1", str(src)]) == 0
    capfd.readouterr()
    assert main(["--workspace", str(ws), "process", "s", "v1", "--until", "pose"]) == 2
    err = capfd.readouterr().err  # what reaches the terminal, pycolmap's own lines included
    assert "error: s/v1: only 0 of 6 frames could be posed. 6 frames have too few features (blur or plain " \
           "surfaces)" in err and "Traceback" not in err
    assert not re.search(r"^[EWF]\d{4}", err, re.M), err  # glog's ERROR lines stay in pycolmap's log
    assert len(_frames(ws)) == 6  # the frames stay


def test_files_that_are_not_what_their_option_says_are_named(tmp_path, capsys):
    from perception.image import PerceptionError
    from perception.training import fit_boundary

    src = tmp_path / "src"
    src.mkdir()
    for i in range(3):
        cv2.imwrite(str(src / f"{i}.png"), _texture(i))
    (src / "camera-intrinsics.txt").write_text("525 0 320\n0 525\n")  # two rows, one short
    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "ingest", "s", "v1", str(src)]) == 0
    bad = tmp_path / "boundaries.json"
    bad.write_text('{"gap": {"weight": 1}}')
    capsys.readouterr()
    assert main(["--workspace", str(ws), "process", "s", "v1", "--boundaries", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {bad}: not an obstacle boundaries file from `mapreview train-obstacles`")
    assert main(["--workspace", str(ws), "process", "s", "v1", "--until", "pose"]) == 2
    err = capsys.readouterr().err
    assert f"error: {src / 'camera-intrinsics.txt'}: not a 3x3 intrinsics matrix" in err and "Traceback" not in err
    assert len(_frames(ws)) == 3  # nothing stored was harmed
    # train-obstacles on frames of one class only: no boundary can be fitted, and it says why.
    with pytest.raises(PerceptionError, match="needs frames with and without obstacles, got 4 of 4 with"):
        fit_boundary(np.array([0.1, 0.2, 0.3, 0.4]), np.ones(4, bool))
