"""`bevpf dataset init` and `bevpf dataset check`: files written, exit codes (0 usable, 1 unusable,
2 bad arguments), one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli import main
from tests.datasets import PIX4D, PIX4D_CENTRE, copy_map, write_recording


@pytest.fixture
def farm(tmp_path, real_data_dir) -> Path:
    copy_map(real_data_dir, PIX4D, tmp_path)
    write_recording(tmp_path / "bags" / "run1", n=6, split="train")
    write_recording(tmp_path / "bags" / "run2", n=6, split="unseen_test")
    return tmp_path


def _init(farm: Path, *extra: str) -> list[str]:
    return ["dataset", "init", "--map", str(farm / Path(PIX4D).name), "--out", str(farm / "dataset.yaml"), *extra]


def test_init_then_check_a_usable_dataset(farm, capsys):
    assert main(_init(farm, "--folder", str(farm / "bags"), "--name", "farm")) == 0
    out = capsys.readouterr().out
    assert "dataset 'farm' written to" in out and "2 recordings (1 train, 1 unseen_test)" in out
    assert main(["dataset", "check", str(farm / "dataset.yaml")]) == 0
    out = capsys.readouterr().out
    assert "run1" in out and "run2" in out and "2 of 2 recordings usable" in out
    for name in ("check.json", "tracks.png", "contact_sheet.png"):
        assert (farm / "check" / name).stat().st_size > 0
        assert str(farm / "check" / name) in out  # says where they are
    assert json.loads((farm / "check" / "check.json").read_text())["usable"] is True


def test_check_with_bad_recordings_exits_1_and_names_each(farm, capsys, tmp_path):
    write_recording(farm / "bags" / "far", n=6, centre=(PIX4D_CENTRE[0], PIX4D_CENTRE[1] + 9000.0), split="seen_test")
    write_recording(farm / "bags" / "blind", n=6, gt=False, split="train")
    assert main(_init(farm, "--folder", str(farm / "bags"))) == 0
    capsys.readouterr()
    assert main(["dataset", "check", str(farm), "--json", "--samples", "2", "--out", str(tmp_path / "c")]) == 1
    captured = capsys.readouterr()
    data = json.loads(captured.out)  # --json: stdout is only the report
    assert data["summary"]["unusable"] == ["blind", "far"]
    assert "tracks:" in captured.err and (tmp_path / "c" / "tracks.png").is_file()
    problems = {r["name"]: r["problems"] for r in data["recordings"]}
    assert "no ground truth" in problems["blind"][0] and "off its map" in problems["far"][0]


def test_bad_arguments_are_one_line_errors_with_exit_2(farm, capsys):
    assert main(["dataset", "check", str(farm / "nope.yaml")]) == 2
    assert "bevpf dataset: error: " in capsys.readouterr().err
    assert main(["dataset", "init", "--map", str(farm / "no.tif"), "--out", str(farm / "d.yaml"),
                 "--train", str(farm / "bags" / "run1")]) == 2
    assert "no.tif: map not found" in capsys.readouterr().err
    assert main(_init(farm, "--train", str(farm / "bags" / "run1"))) == 0
    assert main(_init(farm, "--train", str(farm / "bags" / "run1"))) == 2
    assert "--force" in capsys.readouterr().err
    assert main(_init(farm, "--force", "--split", f"holdout={farm / 'bags' / 'run2'}")) == 0
    assert main(["dataset", "check", str(farm), "--samples", "0"]) == 2
    assert "--samples must be at least 1" in capsys.readouterr().err
    assert main(["dataset", "check", str(farm), "--splits", "seen_test"]) == 2
    assert "split(s) 'seen_test' have no recordings" in capsys.readouterr().err
    (farm / "empty").mkdir()
    assert main(_init(farm, "--force", "--folder", str(farm / "empty"))) == 2
    assert "no recordings found in this folder" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        main(_init(farm, "--split", "holdout"))
    assert exit_.value.code == 2 and "expected NAME=PATH" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["dataset", "init", "--out", str(farm / "d.yaml")])
    assert "--map" in capsys.readouterr().err
