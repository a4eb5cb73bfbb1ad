"""The C codec ``cantools generate_c_source`` makes from drivers/tray.dbc (what a microcontroller DUT would
compile, docs/dut.md) against cantools' Python codec and the project's codec, byte for byte.

A small harness (generated here from the DBC) links the generated ``tray.c`` and reads commands on stdin:
``E id raw...`` packs raw signal values, ``D id hex`` unpacks a frame to raw values, ``P id value...``
packs physical values through the generated ``*_encode(double)`` functions. Over random values of every
signal of every message: the C frames equal cantools' ``encode`` byte for byte, C unpacks cantools' frames to
the same raw values, and the project's codec (``TrayCodec``) decodes the C frames and encodes them back to
the same bytes. The generated ``*_encode`` truncates toward zero where Python rounds: a C DUT must round
(``lround((value - offset) / scale)``) to send the frames the bench sends; the last test pins that down.
"""

from __future__ import annotations

import random
import shutil
import subprocess
import sys
from pathlib import Path
from typing import cast

import cantools
import pytest
from cantools.database.can.c_source import camel_to_snake_case

from drivers.codec import TrayCodec

DBC = Path(__file__).resolve().parents[2] / "drivers" / "tray.dbc"
N_RANDOM = 200          # random frames per message


def _db() -> cantools.database.can.Database:
    db = cantools.database.load_file(str(DBC))
    assert isinstance(db, cantools.database.can.Database)
    return db


def _harness(db: cantools.database.can.Database) -> str:
    """C source: one case per message for each of E (pack raw), D (unpack to raw) and P (pack physical)."""
    e_cases, d_cases, p_cases = [], [], []
    for m in db.messages:
        name = f"tray_{camel_to_snake_case(m.name)}"
        sigs = [camel_to_snake_case(s.name) for s in m.signals]
        read_raw = "".join(f"            s.{sig} = (__typeof__(s.{sig}))strtoll(next_tok(), NULL, 10);\n"
                           for sig in sigs)
        read_phys = "".join(f"            s.{sig} = {name}_{sig}_encode(strtod(next_tok(), NULL));\n"
                            for sig in sigs)
        print_raw = "".join(f'            printf(" %lld", (long long)s.{sig});\n' for sig in sigs)
        pack = (f"            n = {name}_pack(buf, &s, sizeof buf);\n"
                f"            if (n < 0) {{ printf(\"ERR pack %d\\n\", n); break; }}\n"
                f"            print_hex(buf, (size_t)n);\n")
        e_cases.append(f"        case {m.frame_id}: {{\n            struct {name}_t s;\n            {name}_init(&s);\n"
                       f"{read_raw}{pack}            break;\n        }}\n")
        p_cases.append(f"        case {m.frame_id}: {{\n            struct {name}_t s;\n            {name}_init(&s);\n"
                       f"{read_phys}{pack}            break;\n        }}\n")
        d_cases.append(f"        case {m.frame_id}: {{\n            struct {name}_t s;\n"
                       f"            if ({name}_unpack(&s, buf, len) != 0) {{ printf(\"ERR unpack\\n\"); break; }}\n"
                       f'            printf("R");\n{print_raw}'
                       f'            printf("\\n");\n            break;\n        }}\n')
    return f"""#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "tray.h"

static char *next_tok(void) {{ char *t = strtok(NULL, " \\n"); return t ? t : "0"; }}
static void print_hex(const uint8_t *b, size_t n) {{
    printf("H ");
    for (size_t i = 0; i < n; i++) printf("%02x", b[i]);
    printf("\\n");
}}

int main(void) {{
    char line[4096];
    uint8_t buf[64];
    while (fgets(line, sizeof line, stdin)) {{
        char *op = strtok(line, " \\n");
        if (!op) continue;
        long id = strtol(next_tok(), NULL, 10);
        int n;
        if (op[0] == 'E') {{
            switch (id) {{
{''.join(e_cases)}        default: printf("ERR id\\n");
            }}
        }} else if (op[0] == 'P') {{
            switch (id) {{
{''.join(p_cases)}        default: printf("ERR id\\n");
            }}
        }} else {{
            char *hex = next_tok();
            size_t len = strlen(hex) / 2;
            for (size_t i = 0; i < len; i++) {{ unsigned v; sscanf(hex + 2 * i, "%2x", &v); buf[i] = (uint8_t)v; }}
            switch (id) {{
{''.join(d_cases)}        default: printf("ERR id\\n");
            }}
        }}
        fflush(stdout);
    }}
    return 0;
}}
"""


@pytest.fixture(scope="module")
def c_codec(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if shutil.which("gcc") is None:
        pytest.fail("gcc is needed to compile the generated C codec (apt-get install gcc)")
    out = tmp_path_factory.mktemp("c_codec")
    subprocess.run([sys.executable, "-m", "cantools", "generate_c_source", str(DBC), "-o", str(out)], check=True,
                   capture_output=True, timeout=60)
    (out / "harness.c").write_text(_harness(_db()))
    exe = out / "harness"
    subprocess.run(["gcc", "-std=gnu11", "-O0", "-Wall", "-Werror", "-o", str(exe), str(out / "harness.c"),
                    str(out / "tray.c"), "-I", str(out)], check=True, capture_output=True, text=True, timeout=120)
    return exe


def _run(exe: Path, lines: list[str]) -> list[str]:
    r = subprocess.run([str(exe)], input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=60,
                       check=True)
    out = r.stdout.splitlines()
    assert len(out) == len(lines), r.stdout[-500:]
    return out


def _random_raw(sig: cantools.database.can.Signal, rng: random.Random) -> int:
    """A raw value of the signal within its DBC range (as cantools' strict encode accepts); one of its
    choices where the DBC enumerates them (a BenchCommand, a state)."""
    if sig.choices:
        return int(rng.choice(list(sig.choices)))
    lo_bits, hi_bits = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed else \
        (0, (1 << sig.length) - 1)
    lo = max(lo_bits, round(((sig.minimum if sig.minimum is not None else -1e300) - sig.offset) / sig.scale))
    hi = min(hi_bits, round(((sig.maximum if sig.maximum is not None else 1e300) - sig.offset) / sig.scale))
    return rng.choice([lo, hi, rng.randint(lo, hi)]) if rng.random() < 0.2 else rng.randint(lo, hi)


def test_c_frames_equal_cantools_and_the_project_codec_for_every_message(c_codec: Path) -> None:
    db, codec, rng = _db(), TrayCodec(), random.Random(17)
    cases: list[tuple[cantools.database.can.Message, dict[str, int]]] = []
    for m in db.messages:
        for _ in range(N_RANDOM):
            cases.append((m, {s.name: _random_raw(s, rng) for s in m.signals}))
    lines = [f"E {m.frame_id} " + " ".join(str(raw[s.name]) for s in m.signals) for m, raw in cases]
    packed = _run(c_codec, lines)
    expected = [m.encode(raw, scaling=False, strict=True) for m, raw in cases]
    mismatches = [(m.name, raw) for (m, raw), got, want in zip(cases, packed, expected, strict=True)
                  if got != f"H {want.hex()}"]
    assert not mismatches, f"{len(mismatches)} C frames differ from cantools' encode, e.g. {mismatches[:3]}"
    assert {m.name for m, _ in cases} == {m.name for m in db.messages}      # every message, none skipped
    # C unpacks cantools' frames to the raw values they were packed from
    unpacked = _run(c_codec, [f"D {m.frame_id} {want.hex()}" for (m, _), want in zip(cases, expected, strict=True)])
    for (m, raw), got in zip(cases, unpacked, strict=True):
        assert got == "R " + " ".join(str(raw[s.name]) for s in m.signals), (m.name, raw, got)
    # the project's frames: every frame TrayCodec writes (its canonical form of each case: a gap whose valid
    # bit is clear is sent as 0, and so on) packs in C from its raw values to the same bytes, and TrayCodec
    # reads the C frame back to the same value
    canonical = [codec.encode_data(codec.decode_data(m.frame_id, want))[1] for (m, _), want in
                 zip(cases, expected, strict=True)]
    raws = [cast(dict[str, int], m.decode(data, scaling=False, decode_choices=False))
            for (m, _), data in zip(cases, canonical, strict=True)]
    packed = _run(c_codec, [f"E {m.frame_id} " + " ".join(str(raw[s.name]) for s in m.signals)
                            for (m, _), raw in zip(cases, raws, strict=True)])
    for (m, _), got, data in zip(cases, packed, canonical, strict=True):
        assert got == f"H {data.hex()}", m.name
        assert codec.decode_data(m.frame_id, bytes.fromhex(got[2:])) == codec.decode_data(m.frame_id, data)


def test_generated_encode_truncates_where_python_rounds(c_codec: Path) -> None:
    """The pitfall docs/dut.md warns about: ``tray_*_encode(double)`` casts (toward zero), cantools in Python
    and the bench round. A current on the 0.25 mA grid whose division comes out just below the integer packs
    one LSB lower in C."""
    m = _db().get_message_by_name("COIL_CMD")
    sig = m.get_signal_by_name("current_00")
    raw = next(r for r in range(1, 1 << 14) if (r * sig.scale) / sig.scale < r)    # found, not hard-coded
    value = raw * sig.scale
    phys = {s.name: 0.0 for s in m.signals} | {"current_00": value, "enable": 1}
    line = f"P {m.frame_id} " + " ".join(repr(phys[s.name]) for s in m.signals)
    (got,) = _run(c_codec, [line])
    python = m.encode(phys, strict=True)
    assert got != f"H {python.hex()}"
    c_raw = cast(dict[str, int], m.decode(bytes.fromhex(got[2:]), scaling=False))["current_00"]
    py_raw = cast(dict[str, int], m.decode(python, scaling=False))["current_00"]
    assert (c_raw, py_raw) == (raw - 1, raw)
