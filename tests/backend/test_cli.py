"""The process and status commands, as a user runs them."""

from __future__ import annotations

from backend.cli import main


def test_process_skips_what_is_done_and_records_config(tmp_path, capsys, small_drive):
    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "ingest", "demo", "v1", str(small_drive / "v1"), "--fps", "0"]) == 0
    assert main(["--workspace", str(ws), "process", "demo", "v1", "--until", "pose"]) == 0
    assert "ingest: already done" in capsys.readouterr().out
    from backend.workspace import Workspace

    store = Workspace(ws).store()
    with store.reader() as con:
        run = store.last_run(con, "demo", "v1", "ingest")
    assert run["config"]["fps"] == 0.0 and run["config"]["source"] == str(small_drive / "v1")
    assert run["packages"]["duckdb"] and run["packages"]["python"]
    assert run["summary"]["frames"] == 48 and run["ended_at"] >= run["started_at"]


def test_process_of_an_unknown_version_names_what_exists(tmp_path, capsys):
    assert main(["--workspace", str(tmp_path / "ws"), "process", "lobby", "v9"]) == 2
    assert "no version lobby/v9" in capsys.readouterr().err


def test_compare_refuses_bad_pairs_with_one_error_line_and_stores_nothing(tmp_path, capsys, small_drive):
    from backend.workspace import Workspace

    ws = tmp_path / "ws"
    for site, version in (("demo", "v1"), ("demo", "v2"), ("lobby", "v3")):
        assert main(["--workspace", str(ws), "ingest", site, version, str(small_drive / "v1"), "--fps", "0"]) == 0
    capsys.readouterr()
    cases = {
        ("demo", "v1", "v1"): "error: demo/v1: a version cannot be compared with itself",
        ("demo", "v1", "v2"): "error: demo/v1 has no fused map yet; run `mapreview process demo v1` first",
        ("demo", "v1", "v3"): "error: no version demo/v3",  # v3 is a version of another site
    }
    for (site, a, b), said in cases.items():
        assert main(["--workspace", str(ws), "compare", site, a, b]) == 2
        err = capsys.readouterr().err
        assert err.startswith(said) and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    store = Workspace(ws).store()
    with store.reader() as con:
        assert con.execute("SELECT count(*) FROM runs WHERE stage = 'compare'").fetchone() == (0,)
        assert con.execute("SELECT count(*) FROM comparisons").fetchone() == (0,)
        assert con.execute("SELECT count(*) FROM frames").fetchone() == (3 * 48,)


def test_a_reader_that_leaves_early_ends_the_command_quietly(tmp_path):
    # `mapreview frames ... | head -1`: the pipe closes while the command still writes.
    import subprocess
    import sys
    from pathlib import Path

    code = ("import sys; from backend import cli\n"
            "def flood(args):\n"  # a command with much more to say than a pipe holds
            "    for i in range(200000): print(f'line {i} ' + 'x' * 60)\n"
            "    return 0\n"
            "cli.cmd_status = flood\n"
            "sys.exit(cli.main(['--workspace', sys.argv[1], 'status']))\n")
    child = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, cwd=Path(__file__).parents[2])
    assert child.stdout.readline().startswith(b"line 0")
    child.stdout.close()
    err = child.stderr.read().decode()
    assert child.wait(timeout=60) == 141 and "Traceback" not in err and "BrokenPipe" not in err


def test_agreeing_views_sets_the_depth_stages_consistency_rule(tmp_path, capsys):
    """--agreeing-views 2: two agreeing frames of the 8 nearest suitable ones; 1 (or none given)
    is the default, one of the 4 stereo neighbours; 0 is refused with one line."""
    import argparse

    from backend.cli import _depth_config

    def stereo(n):
        return _depth_config(argparse.Namespace(dense_depth="plane-sweep", depth_model="m", depth_width=None,
                                                agreeing_views=n)).stereo

    assert (stereo(2).min_agree, stereo(2).check_views) == (2, 8)
    assert (stereo(None).min_agree, stereo(None).check_views) == (1, 4) == (stereo(1).min_agree, stereo(1).check_views)
    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "process", "s", "v1", "--agreeing-views", "0"]) == 2
    assert "--agreeing-views must be 1 or more" in capsys.readouterr().err
