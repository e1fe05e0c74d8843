"""`mapreview view` refuses what it cannot show with one clear line."""

from __future__ import annotations

from backend.cli import main


def test_view_of_an_empty_workspace_is_refused(tmp_path, capsys):
    ws = str(tmp_path / "ws")
    assert main(["--workspace", ws, "view", "--port", "0"]) == 2
    assert "no site with frames to show; run `mapreview demo`" in capsys.readouterr().err
