"""Zenoh authentication and access control of the bench endpoint (README "Faults and safety", security).

With ``telemetry.auth_dictionary_file`` the bench endpoint refuses a client without a matching user and
password; with ``telemetry.acl_readonly_users`` a watcher's command queries are denied. Loopback only.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from bench.config import TelemetryConfig
from bench.telemetry import NoBench, Telemetry, TelemetryError, endpoint, free_port


def _answer(node_topic: str, payload: bytes) -> tuple[bool, bytes]:
    return True, b'{"ok": true}'


@pytest.fixture
def secured(tmp_path: Path) -> tuple[TelemetryConfig, Path]:
    (tmp_path / "users.txt").write_text("bench:b3nch-pw\noperator:op-pw\nwatcher:w-pw\n")
    for user, pw in (("bench", "b3nch-pw"), ("operator", "op-pw"), ("watcher", "w-pw"), ("mallory", "guess")):
        (tmp_path / f"{user}.pw").write_text(pw + "\n")
    tcfg = replace(TelemetryConfig(), listen_port=free_port(), auth_user="bench",
                   auth_password_file=str(tmp_path / "bench.pw"), auth_dictionary_file=str(tmp_path / "users.txt"),
                   acl_readonly_users="watcher")
    return tcfg, tmp_path


def _client(tcfg: TelemetryConfig, user: str, pw_dir: Path | None) -> Telemetry:
    cfg = replace(tcfg, auth_user=user, auth_password_file=str(pw_dir / f"{user}.pw") if pw_dir else "")
    return Telemetry(cfg, "client", endpoint(tcfg.listen_host, tcfg.listen_port), "client")


def test_an_unauthenticated_client_is_refused_and_a_watcher_may_not_command(
        secured: tuple[TelemetryConfig, Path]) -> None:
    tcfg, pw_dir = secured
    with Telemetry(tcfg, "bench", endpoint(tcfg.listen_host, tcfg.listen_port), "bench") as bench:
        bench.serve("bench/cmd/*", _answer, blocking=False)
        bench.serve("bench/status", _answer, blocking=False)
        anonymous = replace(tcfg, auth_user="", auth_password_file="")
        with pytest.raises(NoBench):
            Telemetry(anonymous, "client", endpoint(tcfg.listen_host, tcfg.listen_port), "client")
        with pytest.raises(NoBench):
            _client(tcfg, "mallory", pw_dir)            # a user the dictionary does not know
        with _client(tcfg, "operator", pw_dir) as op:
            assert op.query("bench/cmd/levitate", b"{}", timeout_s=3.0) == b'{"ok": true}'
        with _client(tcfg, "watcher", pw_dir) as watcher:
            assert watcher.query("bench/status", b"", timeout_s=3.0) == b'{"ok": true}'
            with pytest.raises(NoBench):             # the ACL drops its command query: nobody answers
                watcher.query("bench/cmd/levitate", b"{}", timeout_s=1.0)


def test_a_missing_password_file_is_a_clear_error(tmp_path: Path) -> None:
    tcfg = replace(TelemetryConfig(), listen_port=free_port(), auth_user="bench",
                   auth_password_file=str(tmp_path / "nope.pw"))
    with pytest.raises(TelemetryError, match="auth_password_file"):
        Telemetry(tcfg, "bench", endpoint(tcfg.listen_host, tcfg.listen_port), "bench")
