"""Generate the DBC-derived C helpers that cantools does not produce.

Writes into ``c/``:
  * ``ewb_protocol.h`` -- protocol version and per-frame E2E layout (CRC byte,
    counter byte/shift) from the DBC, for the firmware;
  * ``vector_main.c``  -- test-vector driver: reads lines
    ``<MessageName> <counter> <Signal>=<value> ...`` on stdin and prints
    ``<ID hex> <data hex>`` with counter and CRC filled, using the cantools
    generated pack/encode functions plus ewb_e2e.c.  Also
    ``COUNTERS c0 c1 ...`` -> one ``STATUS:lost`` per counter (C counter checker).

Run via ``regenerate.sh`` (``python -m firmware_protocol.gen_c_extras``).
"""

from __future__ import annotations

import sys
from pathlib import Path

from cantools.database.can.c_source import camel_to_snake_case

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from firmware_protocol.codec import Protocol  # type: ignore  # noqa: E402
else:
    from .codec import Protocol

DB_NAME = "ewb"


def _protocol_h(proto: Protocol) -> str:
    up = DB_NAME.upper()
    out = [
        "/* Generated from ewb.dbc by firmware_protocol/gen_c_extras.py -- do not edit. */",
        "#ifndef EWB_PROTOCOL_H",
        "#define EWB_PROTOCOL_H",
        "",
        f"#define {up}_PROTOCOL_VERSION ({proto.version}u)",
        f"#define {up}_BAUDRATE ({proto.bitrate}u)",
        "",
        "/* E2E layout per frame (AUTOSAR E2E Profile 1 style, see ewb_e2e.h). */",
    ]
    for spec in sorted(proto.frames.values(), key=lambda s: s.frame_id):
        m = f"{up}_{camel_to_snake_case(spec.name).upper()}"
        out += [
            f"#define {m}_CRC_BYTE ({spec.crc_byte}u)",
            f"#define {m}_COUNTER_BYTE ({spec.counter_byte}u)",
            f"#define {m}_COUNTER_SHIFT ({spec.counter_shift}u)",
            f"#define {m}_FOLLOWS_RATE ({int(spec.follows_rate)})",
        ]
    out += ["", "#endif /* EWB_PROTOCOL_H */", ""]
    return "\n".join(out)


def _vector_main_c(proto: Protocol) -> str:
    """vector_main.c: the header, one encoder function a frame, the counter check, main's dispatch."""
    specs = sorted(proto.frames.values(), key=lambda s: s.frame_id)
    out = [
        "/* Generated from ewb.dbc by firmware_protocol/gen_c_extras.py -- do not edit.",
        " * Test-vector driver: see gen_c_extras.py for the stdin/stdout format. */",
        "#include <stdio.h>",
        "#include <stdlib.h>",
        "#include <string.h>",
        "#include \"ewb.h\"",
        "#include \"ewb_e2e.h\"",
        "#include \"ewb_protocol.h\"",
        "",
        "#define MAX_TOKENS 64",
        "",
    ]
    for spec in specs:
        out += _vector_frame_c(spec)
    out += _COUNTERS_C
    out += _main_c(specs)
    return "\n".join(out)


def _frame_names(spec) -> tuple[str, str, str]:
    """(snake_case name, its upper-case macro prefix, the C function that encodes it)."""
    ms = camel_to_snake_case(spec.name)
    return ms, f"{DB_NAME.upper()}_{ms.upper()}", f"vec_{ms}"


def _vector_frame_c(spec) -> list[str]:
    """``vec_<frame>``: the frame's signals from NAME=VALUE tokens, packed, counter and CRC filled."""
    ms, m_up, fn = _frame_names(spec)
    out = [
        f"static int {fn}(char **tok, int ntok, unsigned counter, uint8_t *buf)",
        "{",
        f"    struct {DB_NAME}_{ms}_t msg;",
        "    int i, n;",
        f"    {DB_NAME}_{ms}_init(&msg);",
        "    for (i = 0; i < ntok; i++) {",
        "        char *eq = strchr(tok[i], '=');",
        "        double v;",
        "        if (eq == NULL) { return -1; }",
        "        *eq = '\\0';",
        "        v = strtod(eq + 1, NULL);",
        "        if (0) {",
    ]
    for name in spec.user_signals:
        ss = camel_to_snake_case(name)
        out.append(f"        }} else if (strcmp(tok[i], \"{name}\") == 0) {{")
        out.append(f"            msg.{ss} = {DB_NAME}_{ms}_{ss}_encode(v);")
    out += [
        "        } else {",
        "            fprintf(stderr, \"unknown signal %s\\n\", tok[i]);",
        "            return -1;",
        "        }",
        "    }",
        f"    msg.{camel_to_snake_case(spec.counter_signal)} = (uint8_t)counter;",
        f"    msg.{camel_to_snake_case(spec.crc_signal)} = 0u;",
        f"    n = {DB_NAME}_{ms}_pack(buf, &msg, {m_up}_LENGTH);",
        "    if (n < 0) { return n; }",
        f"    ewb_e2e_protect(buf, (size_t)n, {m_up}_FRAME_ID, {m_up}_CRC_BYTE);",
        "    return n;",
        "}",
        "",
    ]
    return out


#: ``COUNTERS c0 c1 ...``: the C counter checker's status and lost count per counter
_COUNTERS_C = [
    "static void counters(char **tok, int ntok)",
    "{",
    "    ewb_e2e_counter_checker_t chk;",
    "    static const char *names[] = {\"INITIAL\", \"OK\", \"REPEATED\", \"JUMP\"};",
    "    int i;",
    "    ewb_e2e_counter_init(&chk);",
    "    for (i = 0; i < ntok; i++) {",
    "        uint8_t lost = 0u;",
    "        ewb_e2e_counter_status_t st = ewb_e2e_counter_check(&chk, (uint8_t)atoi(tok[i]), &lost);",
    "        printf(\"%s%s:%u\", i ? \" \" : \"\", names[st], (unsigned)lost);",
    "    }",
    "    printf(\"\\n\");",
    "}",
    "",
]


def _main_c(specs: list) -> list[str]:
    """main: a line of stdin to its frame's ``vec_<frame>`` (by name) or to ``counters``."""
    out = [
        "int main(void)",
        "{",
        "    char line[4096];",
        "    while (fgets(line, sizeof(line), stdin) != NULL) {",
        "        char *tok[MAX_TOKENS];",
        "        int ntok = 0, n = -1, i;",
        "        unsigned id = 0u;",
        "        uint8_t buf[8];",
        "        char *p = strtok(line, \" \\t\\r\\n\");",
        "        while (p != NULL && ntok < MAX_TOKENS) { tok[ntok++] = p; p = strtok(NULL, \" \\t\\r\\n\"); }",
        "        if (ntok == 0) { continue; }",
        "        if (strcmp(tok[0], \"COUNTERS\") == 0) { counters(tok + 1, ntok - 1); fflush(stdout); continue; }",
        "        if (ntok < 2) { printf(\"ERROR\\n\"); continue; }",
        "        if (0) {",
    ]
    for spec in specs:
        _ms, m_up, fn = _frame_names(spec)
        out.append(f"        }} else if (strcmp(tok[0], \"{spec.name}\") == 0) {{")
        out.append(f"            id = {m_up}_FRAME_ID; n = {fn}(tok + 2, ntok - 2, (unsigned)atoi(tok[1]), buf);")
    out += [
        "        }",
        "        if (n < 0) { printf(\"ERROR\\n\"); fflush(stdout); continue; }",
        "        printf(\"%03X \", id);",
        "        for (i = 0; i < n; i++) { printf(\"%02x\", buf[i]); }",
        "        printf(\"\\n\");",
        "        fflush(stdout);",
        "    }",
        "    return 0;",
        "}",
        "",
    ]
    return out


def generate(out_dir: str | Path, dbc_path: str | Path | None = None) -> list[Path]:
    proto = Protocol(dbc_path) if dbc_path else Protocol()
    out_dir = Path(out_dir)
    files = {out_dir / "ewb_protocol.h": _protocol_h(proto),
             out_dir / "vector_main.c": _vector_main_c(proto)}
    for path, text in files.items():
        path.write_text(text)
    return list(files)


if __name__ == "__main__":
    target = sys.argv[1] if len(sys.argv) > 1 else str(Path(__file__).with_name("c"))
    for p in generate(target):
        print(f"wrote {p}")
