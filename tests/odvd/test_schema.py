"""The ODVD parser: grammar, errors that name file and line, and cluon-msc's proto2 output as the oracle."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from odvd import DEFAULT_ODVD_FILES, MessageSet, OdvdError, parse_odvd, to_proto
from odvd.schema import load_odvd
from tests.support.require import shared_file

GRAMMAR = """
// line comment
package demo.pkg;
/* block
   comment */
message Inner [id = 3] { int8 a; string s [default = "hi there"]; }
message Outer [ id = 4, ] {
  Inner inner [id = 1];
  uint64 big [id = 2, default = 18446744073709551615];
  double d [default = -1.5 id = 3];
  bool flag [id = 4, default = true];
  float f [ default = 2 id = 5 ];
  int16 k [id = 6];
}
message Empty [id = 5] {}
"""


def test_grammar_package_comments_ids_defaults_nested() -> None:
    spec = parse_odvd(GRAMMAR, "g.odvd")
    assert spec.package == "demo.pkg"
    names = [m.name for m in spec.messages]
    assert names == ["demo.pkg.Inner", "demo.pkg.Outer", "demo.pkg.Empty"]
    inner, outer, empty = spec.messages
    assert [(f.name, f.id) for f in inner.fields] == [("a", 1), ("s", 2)]
    assert inner.fields[1].default == "hi there"
    assert [(f.name, f.id, f.default) for f in outer.fields] == [
        ("inner", 1, None),
        ("big", 2, 2**64 - 1),
        ("d", 3, -1.5),
        ("flag", 4, True),
        ("f", 5, 2.0),
        ("k", 6, None),
    ]
    assert outer.fields[0].type == "demo.pkg.Inner"
    assert empty.fields == ()


def test_implicit_ids_count_only_fields_without_id() -> None:
    spec = parse_odvd("message M [id = 1] { int8 a [id = 5]; int8 b; int8 c; int8 d [id = 9]; int8 e; }")
    assert [(f.name, f.id) for f in spec.messages[0].fields] == [("a", 5), ("b", 1), ("c", 2), ("d", 9), ("e", 3)]


def test_defaults_survive_into_protobuf_classes() -> None:
    ms = MessageSet([parse_odvd(GRAMMAR, "g.odvd")])
    outer = ms.decode("demo.pkg.Outer", b"")
    assert (outer.big, outer.d, outer.flag, outer.f, outer.inner.s) == (2**64 - 1, -1.5, True, 2.0, "hi there")
    # Encoding writes every field, defaults as values.
    assert ms.decode("demo.pkg.Outer", ms.encode(outer)).big == 2**64 - 1


@pytest.mark.parametrize(
    ("text", "line", "reason"),
    [
        ("message A [id = 03] {}", 1, "natural number"),
        ("message A {}", 1, "expected '['"),
        ("\n\nmessage A [id = 1] { int8 x }", 3, "expected ';'"),
        ("message A [id = 1] {}\nmessage B [id = 1] {}", 2, "id 1 is already used"),
        ("message A [id = 1] {}\nmessage A [id = 2] {}", 2, "already defined"),
        ("message A [id = 1] {\n int8 x [id = 1];\n int8 x [id = 2]; }", 3, "already defined"),
        ("message A [id = 1] {\n int8 x [id = 2];\n int8 y [id = 2]; }", 3, "field id 2"),
        ("message A [id = 1] {\n int8 x [id = 1];\n int8 y; }", 3, "next free number"),
        ("message A [id = 1] { int8 x [default = 300]; }", 1, "out of range"),
        ("message A [id = 1] { int8 x [default = 1e5]; }", 1, ""),
        ("message A [id = 1] { bool x [default = 1]; }", 1, "does not fit"),
        ("message A [id = 1] { int8 9x; }", 1, ""),
        ("message A [id = 1] { int8 x [colour = 1]; }", 1, "unknown field option"),
        ("/* never closed\nmessage A [id = 1] {}", 1, "unterminated"),
        ("message A [id = 1] { int8 x;", 1, "end of file"),
        ("message A [id = 1] { int8 x; } $", 1, "unexpected character"),
    ],
)
def test_errors_name_file_line_and_reason(text: str, line: int, reason: str) -> None:
    with pytest.raises(OdvdError) as err:
        parse_odvd(text, "bad.odvd")
    assert err.value.source == "bad.odvd"
    assert err.value.line == line
    assert reason in err.value.reason
    assert str(err.value).startswith(f"bad.odvd:{line}:")


def test_unknown_nested_type_is_reported_with_its_line() -> None:
    with pytest.raises(OdvdError) as err:
        MessageSet([parse_odvd("message A [id = 100] {\n  x.Missing m [id = 1];\n}", "n.odvd")])
    assert (err.value.source, err.value.line) == ("n.odvd", 2)


def test_message_sets_reject_ids_clashing_across_files() -> None:
    a = parse_odvd("message A [id = 1030] {}", "a.odvd")
    with pytest.raises(OdvdError, match="1030"):
        MessageSet([load_odvd(DEFAULT_ODVD_FILES[0]), a])


def test_extension_ids_collide_with_nothing_in_the_standard_set() -> None:
    full = load_odvd(shared_file("opendlv-standard-message-set-v0.9.10.odvd"))
    ours = load_odvd(DEFAULT_ODVD_FILES[1])
    assert {m.id for m in full.messages}.isdisjoint({m.id for m in ours.messages})
    # Our subset of the standard set carries the standard names, ids and field layouts.
    by_name = {m.name: m for m in full.messages}
    for m in load_odvd(DEFAULT_ODVD_FILES[0]).messages:
        ref = by_name[m.name]
        assert m.id == ref.id
        assert [(f.type, f.name, f.id) for f in m.fields] == [(f.type, f.name, f.id) for f in ref.fields]


@pytest.mark.parametrize("text", [GRAMMAR, "message A [id = 1] {}", "message a.b.C [id = 7] { a.b.C2 x [id = 1]; }"])
def test_proto_text_equals_cluon_msc(tmp_path: Path, pycluon_bin: Path, text: str) -> None:
    src = tmp_path / "spec.odvd"
    src.write_text(text)
    ref = subprocess.run(
        [str(pycluon_bin / "cluon-msc"), "--proto", str(src)], capture_output=True, text=True, check=True
    ).stdout
    assert to_proto(parse_odvd(text)) == ref


@pytest.mark.parametrize("path", DEFAULT_ODVD_FILES, ids=lambda p: p.name)
def test_cic_odvd_proto_command_equals_cluon_msc(pycluon_bin: Path, path: Path, cic: list[str]) -> None:
    ref = subprocess.run(
        [str(pycluon_bin / "cluon-msc"), "--proto", str(path)], capture_output=True, text=True, check=True
    ).stdout
    ours = subprocess.run([*cic, "odvd", "proto", str(path)], capture_output=True, text=True, check=True).stdout
    assert ours == ref


def test_cic_odvd_proto_reports_errors(tmp_path: Path, cic: list[str]) -> None:
    bad = tmp_path / "bad.odvd"
    bad.write_text("message A [id = 1] {\n  int8 x\n}\n")
    r = subprocess.run([*cic, "odvd", "proto", str(bad)], capture_output=True, text=True)
    assert r.returncode == 1
    assert f"{bad}:3: expected ';'" in r.stderr
