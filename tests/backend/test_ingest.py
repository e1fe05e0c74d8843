"""Ingest of good and bad drives, through the CLI as a user runs it."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from backend.cli import main
from backend.workspace import Workspace


def _image(seed: int, size=(320, 240), blur: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = (rng.random((size[1] // 8, size[0] // 8, 3)) * 255).astype(np.uint8)
    img = cv2.resize(img, size, interpolation=cv2.INTER_NEAREST)
    if blur:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    return img


def _folder(path: Path, n: int, suffix=".jpg", size=(320, 240)) -> Path:
    path.mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(path / f"img_{i}{suffix}"), _image(i, size))
    return path


def _ingest(ws: Path, *args: str) -> int:
    return main(["--workspace", str(ws), "ingest", *args])


def _frames(ws: Path, site="s", version="v1") -> list[tuple]:
    store = Workspace(ws).store()
    with store.reader() as con:
        vid = store.version_id(con, site, version)
        if vid is None:
            return []
        return con.execute("SELECT idx, image_path, source_name, width, height FROM frames WHERE version_id = ? "
                           "ORDER BY idx", [vid]).fetchall()


def test_image_folder_in_natural_order_copied_and_idempotent(tmp_path, capsys):
    src = _folder(tmp_path / "drive", 12)
    ws = tmp_path / "ws"
    assert _ingest(ws, "s", "v1", str(src)) == 0
    frames = _frames(ws)
    assert [f[2] for f in frames] == [f"img_{i}.jpg" for i in range(12)]  # img_10 after img_9
    vdir = Workspace(ws).version_dir("s", "v1")
    for _idx, rel, name, w, h in frames:
        assert (vdir / rel).read_bytes() == (src / name).read_bytes()  # copied byte for byte
        assert (w, h) == (320, 240)
    assert "12 frames ingested" in capsys.readouterr().out
    assert _ingest(ws, "s", "v1", str(src)) == 0
    assert "nothing to do" in capsys.readouterr().out
    assert _frames(ws) == frames
    assert len([p for p in vdir.iterdir() if p.name.startswith("frames-")]) == 1


def test_a_touched_source_is_the_same_an_edited_one_is_not(tmp_path, capsys):
    import os

    src = _folder(tmp_path / "drive", 5)
    ws = tmp_path / "ws"
    assert _ingest(ws, "s", "v1", str(src), "--blur-ratio", "0") == 0
    capsys.readouterr()
    for p in src.iterdir():  # copied back from a backup, or checked out again: new modification times
        os.utime(p, (1_000_000_000, 1_000_000_000))
    assert _ingest(ws, "s", "v1", str(src), "--blur-ratio", "0") == 0
    assert "nothing to do" in capsys.readouterr().out
    data = bytearray((src / "img_2.jpg").read_bytes())
    data[-3] ^= 0xFF  # one byte of the image data changed, the size kept
    (src / "img_2.jpg").write_bytes(bytes(data))
    assert _ingest(ws, "s", "v1", str(src), "--blur-ratio", "0") == 2
    assert "already holds 5 frames" in capsys.readouterr().err


def test_a_version_ingested_with_the_old_fingerprint_stays_current(tmp_path, capsys):
    from backend.ingest import _old_fingerprint

    src = _folder(tmp_path / "drive", 4)
    ws = tmp_path / "ws"
    assert _ingest(ws, "s", "v1", str(src), "--blur-ratio", "0") == 0
    store = Workspace(ws).store()
    with store.transaction() as con:  # as stored before 2026-12-16: names, sizes, modification times
        run = store.last_run(con, "s", "v1", "ingest")
        summary = {k: v for k, v in run["summary"].items() if k != "content_fingerprint"}
        summary["fingerprint"] = _old_fingerprint(src)
        con.execute("UPDATE runs SET summary = ? WHERE run_id = ?", [json.dumps(summary), run["run_id"]])
    capsys.readouterr()
    assert _ingest(ws, "s", "v1", str(src), "--blur-ratio", "0") == 0
    assert "nothing to do" in capsys.readouterr().out


def test_corrupt_and_non_image_files_are_skipped_by_name(tmp_path, capsys):
    src = _folder(tmp_path / "drive", 6)
    good = (src / "img_3.jpg").read_bytes()
    (src / "img_3.jpg").write_bytes(good[:-2])  # truncated JPEG: no end-of-image marker
    (src / "img_4.jpg").write_bytes(b"\x00" * 500)  # garbage with an image name
    (src / "notes.txt").write_text("drive notes")
    ws = tmp_path / "ws"
    assert _ingest(ws, "s", "v1", str(src), "--blur-ratio", "0") == 0
    err = capsys.readouterr().err
    # OpenCV 5 refuses a truncated JPEG; OpenCV 4 decodes it grey-filled and the marker check catches it.
    assert "img_3.jpg: truncated JPEG" in err or "img_3.jpg: cannot decode image" in err
    assert "img_4.jpg: cannot decode image" in err
    assert "notes.txt: not an image file (.txt)" in err
    assert [f[2] for f in _frames(ws)] == ["img_0.jpg", "img_1.jpg", "img_2.jpg", "img_5.jpg"]


def test_duplicate_frames_are_skipped_naming_the_frame_they_repeat(tmp_path, capsys):
    # A stopped robot's repeated frames or a copied file: the same pixels (here one as PNG, one as
    # a byte-identical copy) give SfM no motion; a frame that differs in one pixel is kept.
    src = _folder(tmp_path / "drive", 4, suffix=".png")
    (src / "img_4.png").write_bytes((src / "img_1.png").read_bytes())
    cv2.imwrite(str(src / "img_5.png"), _image(1))  # written again: the same pixels
    almost = _image(1)
    almost[0, 0] += 1
    cv2.imwrite(str(src / "img_6.png"), almost)
    ws = tmp_path / "ws"
    assert _ingest(ws, "s", "v1", str(src), "--blur-ratio", "0") == 0
    err = capsys.readouterr().err
    assert "img_4.png: the same image as img_1.png (a duplicate frame)" in err
    assert "img_5.png: the same image as img_1.png" in err
    assert [f[2] for f in _frames(ws)] == ["img_0.png", "img_1.png", "img_2.png", "img_3.png", "img_6.png"]


@pytest.mark.parametrize("case", ["missing", "empty", "only_text", "mixed_sizes", "bad_video", "single_image",
                                  "tiny_images"])
def test_bad_input_gives_one_clear_error_and_stores_nothing(tmp_path, capsys, case):
    src = tmp_path / "src"
    expected = {
        "missing": "no such file or folder",
        "empty": "the folder is empty",
        "only_text": "no readable images",
        "mixed_sizes": "images of different sizes: 3 are 320x240 (e.g. img_0.jpg); 1 are 160x120 (e.g. small.jpg)",
        "bad_video": "cannot open video",
        "single_image": "a single image is not a drive",
        "tiny_images": "no readable images (3 files skipped: 0.png: too small to map: 1x1 pixels (at least 32",
    }[case]
    if case == "empty":
        src.mkdir()
    elif case == "only_text":
        src.mkdir()
        (src / "a.txt").write_text("x")
    elif case == "mixed_sizes":
        _folder(src, 3)
        cv2.imwrite(str(src / "small.jpg"), _image(9, (160, 120)))
    elif case == "bad_video":
        src = tmp_path / "drive.mp4"
        src.write_bytes(np.random.default_rng(0).bytes(20000))
    elif case == "single_image":
        src = tmp_path / "one.png"
        cv2.imwrite(str(src), _image(0))
    elif case == "tiny_images":
        src.mkdir()
        for i in range(3):
            cv2.imwrite(str(src / f"{i}.png"), np.full((1, 1, 3), 40 * i, np.uint8))
    ws = tmp_path / "ws"
    assert _ingest(ws, "s", "v1", str(src)) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and expected in err and str(src) in err
    assert "Traceback" not in err
    assert _frames(ws) == []
    vdir = Workspace(ws).version_dir("s", "v1")
    assert not vdir.exists() or not any(vdir.iterdir())
    # The failure is recorded, with its error, for `mapreview status`.
    assert main(["--workspace", str(ws), "status", "--json", str(tmp_path / "st.json")]) == 0
    status = json.loads((tmp_path / "st.json").read_text())
    assert status["sites"] == [] and expected in status["failures"][0]["error"]


def _video(path: Path, n: int, fps: float = 24.0, blurred: tuple[int, ...] = (), size=(320, 240)) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert writer.isOpened()
    base = _image(1, (size[0] * 2, size[1] * 2))
    for i in range(n):
        frame = base[i: i + size[1], i: i + size[0]].copy()  # a slow pan
        if i in blurred:
            frame = cv2.GaussianBlur(frame, (0, 0), 4)
        writer.write(frame)
    writer.release()
    return path


def test_video_at_target_rate_with_sharpest_frame_per_window(tmp_path):
    # 96 frames at 24 fps = 4 s; at 2 fps: 8 windows of 12 frames. In window 2 (frames 24-35)
    # every frame but 30 is blurred: frame 30 must be the one kept.
    blurred = tuple(i for i in range(24, 36) if i != 30)
    src = _video(tmp_path / "drive.avi", 96, blurred=blurred)
    ws = tmp_path / "ws"
    assert _ingest(ws, "s", "v1", str(src), "--fps", "2") == 0
    frames = _frames(ws)
    assert len(frames) == 8
    assert frames[2][2] == "drive.avi@frame 30"
    store = Workspace(ws).store()
    with store.reader() as con:
        times = [r[0] for r in con.execute("SELECT timestamp_s FROM frames ORDER BY idx").fetchall()]
    assert times[2] == pytest.approx(30 / 24)
    assert all(b > a for a, b in zip(times, times[1:]))


def test_blurred_frames_among_sharp_ones_are_rejected(tmp_path, capsys):
    src = tmp_path / "drive"
    src.mkdir()
    for i in range(10):
        cv2.imwrite(str(src / f"f{i:02d}.png"), _image(i, blur=5 if i == 4 else 0))
    ws = tmp_path / "ws"
    assert _ingest(ws, "s", "v1", str(src)) == 0
    assert "f04.png" not in [f[2] for f in _frames(ws)] and len(_frames(ws)) == 9
    assert "skipped f04.png: blurred" in capsys.readouterr().err


def test_sequence_folder_uses_colour_frames_and_timestamps(tmp_path, small_drive):
    ws = tmp_path / "ws"
    assert _ingest(ws, "demo", "v1", str(small_drive / "v1"), "--fps", "0") == 0
    frames = _frames(ws, "demo")
    assert len(frames) == 48 and all(f[2].endswith(".color.png") for f in frames)
    store = Workspace(ws).store()
    with store.reader() as con:
        t = con.execute("SELECT timestamp_s FROM frames ORDER BY idx").fetchall()
    drive = json.loads((small_drive / "v1" / "drive.json").read_text())
    assert [r[0] for r in t] == pytest.approx([f["timestamp"] for f in drive["frames"]], abs=1e-6)
    # At 1 fps the 0.58 s frame spacing keeps one frame in each second of drive time.
    assert _ingest(ws, "demo", "v2", str(small_drive / "v2"), "--fps", "1") == 0
    assert len(_frames(ws, "demo", "v2")) == int(drive["frames"][-1]["timestamp"]) + 1


def test_other_source_needs_force_and_then_replaces(tmp_path, capsys):
    ws = tmp_path / "ws"
    a, b = _folder(tmp_path / "a", 4), _folder(tmp_path / "b", 6)
    assert _ingest(ws, "s", "v1", str(a)) == 0
    assert _ingest(ws, "s", "v1", str(b)) == 2
    assert "already holds 4 frames" in capsys.readouterr().err and len(_frames(ws)) == 4
    assert _ingest(ws, "s", "v1", str(b), "--force") == 0
    frames = _frames(ws)
    assert len(frames) == 6
    vdir = Workspace(ws).version_dir("s", "v1")
    folders = [p.name for p in vdir.iterdir()]
    assert folders == [frames[0][1].split("/")[0]]  # the old frames are gone


def test_invalid_names_are_refused(tmp_path, capsys):
    src = _folder(tmp_path / "a", 2)
    assert _ingest(tmp_path / "ws", "../etc", "v1", str(src)) == 2
    assert "invalid site name '../etc'" in capsys.readouterr().err


def test_a_truncated_video_is_ingested_with_a_note_that_it_ends_early(tmp_path, capsys):
    # The first 30 % of a 96-frame video: its header still announces 96 frames, 29-30 decode.
    whole = _video(tmp_path / "whole.avi", 96).read_bytes()
    src = tmp_path / "drive.avi"
    src.write_bytes(whole[: int(0.3 * len(whole))])
    ws = tmp_path / "ws"
    assert _ingest(ws, "s", "v1", str(src), "--fps", "0") == 0
    err = capsys.readouterr().err
    n = len(_frames(ws))
    assert 25 <= n <= 30
    assert f"drive.avi: the video ends early: {n} of the 96 frames its header announces decoded" in err
    # A whole video says nothing of the kind.
    assert _ingest(tmp_path / "ws2", "s", "v1", str(tmp_path / "whole.avi"), "--fps", "0") == 0
    assert "ends early" not in capsys.readouterr().err
