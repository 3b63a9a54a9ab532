"""experiments/cliff_map.py's refusal of a controller whose gains are not the race's."""

from pathlib import Path

import pytest

from experiments import cliff_map as M

RACE = Path(__file__).resolve().parents[1] / "docs" / "race.json"


def test_a_controller_with_other_gains_is_refused_with_exit_code_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        M.main(["--race", str(RACE), "--controller", "pid", "--out", str(tmp_path)])
    assert e.value.code == 2
    assert "--controller pid: its gains are not those of the run's poarc" in capsys.readouterr().err
    assert not (tmp_path / "cliff_map.json").exists()
