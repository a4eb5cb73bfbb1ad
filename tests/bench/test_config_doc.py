"""``config --dump [PROCEDURE]`` and ``list --all-keys``: every key explained, and the dump loads back."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

from bench.cli import main as cli_main
from bench.config import _leaves, _schema, load_config
from bench.config_doc import describe_text, dump_toml, pattern_text, type_text
from procedures import PROCEDURES


@pytest.mark.parametrize("procedure", [None, *PROCEDURES])
def test_the_dump_loads_back_to_the_configuration_it_describes(tmp_path: Path, procedure: str | None) -> None:
    base = dict(PROCEDURES[procedure].defaults) if procedure else None
    text = dump_toml(base, title=procedure or "")
    path = tmp_path / "c.toml"
    path.write_text(text)
    assert load_config(path) == load_config(base=base)
    doc = tomllib.loads(text)
    for leaf in _leaves(_schema()):                       # every key is in it, with its type and default
        table, _, name = leaf.key.rpartition(".")
        assert name in (doc[table] if table else doc), leaf.key
        assert f"#   {type_text(leaf)}; default" in text, leaf.key


def test_config_dump_cli_writes_a_new_file_or_refuses(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ecc.toml"
    assert cli_main(["config", "--dump", "eccentric-load", "-o", str(out)]) == 0
    assert load_config(out) == load_config(base=dict(PROCEDURES["eccentric-load"].defaults))
    assert "eccentric-load sets" in out.read_text()
    capsys.readouterr()
    assert cli_main(["config", "--dump", "eccentric-load", "-o", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert cli_main(["config", "--dump", "no-such-procedure"]) == 2
    assert "no-such-procedure" in capsys.readouterr().err
    assert cli_main(["config"]) == 2


def test_types_read_as_words_not_regular_expressions() -> None:
    assert pattern_text(r"[A-Za-z0-9_-]{1,32}") == "1-32 characters of A-Z a-z 0-9 _ -"
    assert pattern_text(r"|[A-Za-z0-9_.-]{1,64}") == "empty, or 1-64 characters of A-Z a-z 0-9 _ . -"
    assert pattern_text(r"127\.0\.0\.1|::1|localhost|[0-9.]{7,15}").startswith("127.0.0.1, or ::1, or localhost")
    leaves = {leaf.key: leaf for leaf in _leaves(_schema())}
    assert type_text(leaves["controller.kp_a_per_m"]) == "number in (0, 100000] A/m"
    assert type_text(leaves["controller.kind"]) == ("one of: pd, proposed, pose, pose-qp, local-integrators, or a "
                                                    "control law from another package")
    assert type_text(leaves["control.delay_samples"]) == "integer in [0, 10] samples"


@pytest.mark.parametrize("width", [72, 100])
def test_all_keys_fit_the_width_and_group_by_table(width: int) -> None:
    text = describe_text(width)
    assert max(len(line) for line in text.splitlines()) <= width
    tables = [m.group(1) for m in re.finditer(r"^\[(\w+)\]", text, re.M)]
    assert tables[:3] == ["bus", "controller", "control"] and "telemetry" in tables
    assert "{1,32}" not in text                           # the bench id's type is words now
