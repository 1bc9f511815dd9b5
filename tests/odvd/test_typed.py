"""Protocols generated from the .odvd files (odvd/types) and the typed accessors (odvd.typed).

The checked-in modules are what the generator writes now; every Protocol names exactly the fields of the
run-time class; mypy --strict accepts correct use and reports the mistakes the types exist to catch.
"""

from __future__ import annotations

import importlib
import inspect
import subprocess
import sys
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import mypy.api
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import odvd.types
from odvd import DEFAULT_ODVD_FILES, OdvdError, UnknownMessageError, default_message_set, typed
from odvd.messages import MessageSet
from odvd.schema import parse_odvd
from odvd.stubs import GENERATED_MARKER, StubSource, generate_stubs, module_of, stub_files
from odvd.tools import odvd_main
from odvd.types import cluon_data, opendlv_system
from odvd.types.cic import LinkStatus, NeighbourState, VehicleStatus

REPO = Path(__file__).resolve().parents[2]
TYPES = REPO / "odvd" / "types"
PYPROJECT = REPO / "pyproject.toml"
ms = default_message_set()


def _protocol(name: str) -> type:
    module, cls = module_of(name)
    return getattr(importlib.import_module(f"odvd.types.{module}"), cls)  # type: ignore[no-any-return]


# --- the checked-in modules -------------------------------------------------------------------------


def test_checked_in_modules_are_what_the_generator_writes() -> None:
    want = stub_files(DEFAULT_ODVD_FILES, TYPES)
    have = {p.name: p.read_text(encoding="utf-8") for p in TYPES.glob("*.py")}
    assert sorted(have) == sorted(want)
    fix = "cd odvd && cic odvd stubs " + " ".join(p.name for p in DEFAULT_ODVD_FILES) + " --out types"
    for name, text in want.items():
        assert have[name] == text, f"odvd/types/{name} is stale; regenerate: {fix}"
    header = want["cic.py"].splitlines()[:2]
    assert header == [
        f"{GENERATED_MARKER} from cluon-data.odvd, opendlv-standard.odvd and cic.odvd: do not edit.",
        "# Regenerate in the folder above this one: cic odvd stubs opendlv-standard.odvd cic.odvd --out types",
    ]


def test_cli_writes_the_same_modules_only_when_changed_and_removes_stale_ones(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "types"
    files = [str(p) for p in DEFAULT_ODVD_FILES]
    assert odvd_main(["stubs", *files, "--out", str(out)]) == 0
    assert sorted(capsys.readouterr().out.split()) == sorted(str(out / n) for n in stub_files(files, out))
    assert {p.name: p.read_text() for p in out.glob("*.py")} == stub_files(files, out)
    (out / "gone.py").write_text(GENERATED_MARKER + " from old.odvd: do not edit.\n")
    (out / "mine.py").write_text("# not generated\n")
    assert odvd_main(["stubs", *files, "--out", str(out)]) == 0
    assert capsys.readouterr().out.split() == [str(out / "gone.py")]
    assert not (out / "gone.py").exists() and (out / "mine.py").exists()
    assert odvd_main(["stubs", str(tmp_path / "missing.odvd"), "--out", str(out)]) == 1
    assert "missing.odvd:0: cannot read" in capsys.readouterr().err


def test_checked_in_modules_pass_ruff() -> None:
    paths = [str(TYPES), str(REPO / "odvd" / "typed.py"), str(REPO / "odvd" / "stubs.py")]
    for args in (["check"], ["format", "--check"]):
        r = subprocess.run(
            [sys.executable, "-m", "ruff", *args, "--config", str(PYPROJECT), *paths], capture_output=True, text=True
        )
        assert r.returncode == 0, r.stdout + r.stderr


# --- Protocols against the run-time classes ----------------------------------------------------------


def _python_type(value: object) -> object:
    return type(value) if not hasattr(value, "DESCRIPTOR") else ms.name_of(value)  # nested: the message name


def _protocol_fields(proto: type) -> dict[str, object]:
    """Attribute -> Python type (scalars) or full message name (nested, a read-only property)."""
    fields: dict[str, object] = {}
    for name, hint in typing.get_type_hints(proto).items():
        if typing.get_origin(hint) is not typing.ClassVar:
            fields[name] = hint
    for name, attr in vars(proto).items():
        if isinstance(attr, property):
            assert attr.fset is None, f"{proto.__name__}.{name} is a message field: protobuf refuses assignment"
            fields[name] = typing.get_type_hints(attr.fget)["return"].ODVD_NAME
    return fields


@pytest.mark.parametrize("name", ms.names)
def test_protocol_has_exactly_the_runtime_fields(name: str) -> None:
    proto = _protocol(name)
    assert proto.ODVD_NAME == name  # type: ignore[attr-defined]
    assert proto.ODVD_ID == ms.id_of(name)  # type: ignore[attr-defined]
    cls = ms.cls(name)
    instance = cls()
    runtime = {f.name: _python_type(getattr(instance, f.name)) for f in cls.DESCRIPTOR.fields}
    assert _protocol_fields(proto) == runtime
    # the constructor: keyword-only, one parameter per field, nested ones also as dicts
    params = list(inspect.signature(vars(proto)["__init__"], eval_str=True).parameters.values())[1:]
    assert all(p.kind is inspect.Parameter.KEYWORD_ONLY for p in params)
    ctor = {p.name: p.annotation for p in params}
    assert list(ctor) == [f.name for f in ms.spec(name).fields]  # declaration order
    for field, kind in runtime.items():
        if isinstance(kind, str):
            assert ctor[field] == _protocol(kind) | Mapping[str, Any]
        else:
            assert ctor[field] is kind


def test_every_generated_class_is_a_message_of_the_default_set() -> None:
    generated = []
    for module in odvd.types.__all__:
        mod = importlib.import_module(f"odvd.types.{module}")
        for cls_name in mod.__all__:
            generated.append(getattr(mod, cls_name).ODVD_NAME)
    assert sorted(generated) == ms.names


def test_messages_with_the_same_fields_stay_distinct_types() -> None:
    a, b = opendlv_system.SignalStatusMessage, opendlv_system.SystemOperationState
    assert _protocol_fields(a) == _protocol_fields(b)
    assert typing.get_type_hints(a)["ODVD_NAME"] != typing.get_type_hints(b)["ODVD_NAME"]  # Literal[...]


# --- mypy: the types bite ----------------------------------------------------------------------------

GOOD = """\
from odvd import default_message_set, typed
from odvd.types import opendlv_proxy
from odvd.types.cic import NeighbourState, VehicleStatus
from odvd.types.cluon_data import TimeStamp

ms = default_message_set()
st: VehicleStatus = typed.new(ms, VehicleStatus, whoami="XC90", latitude=57.7, localSequence=1)
st.latitude = 57.71
st.localSequence += 1
who: str = st.whoami
again: VehicleStatus = typed.decode(ms, VehicleStatus, ms.encode(typed.as_message(st)))
env = ms.envelope(typed.as_message(st), sender_stamp=3)
unpacked: VehicleStatus = typed.unpack(ms, VehicleStatus, env)
ns = typed.new(ms, NeighbourState, status={"whoami": "a"}, nodeId=2)
ns.status.whoami = "b"
speed: float = typed.new(ms, NeighbourState, status=st).status.speedLongitudinal
make = typed.cls_of(ms, opendlv_proxy.GroundSpeedReading)
gs: opendlv_proxy.GroundSpeedReading = make(groundSpeed=3.0)
ts: TimeStamp = typed.new(ms, TimeStamp, seconds=1, microseconds=2)
name: str = VehicleStatus.ODVD_NAME
narrowed: VehicleStatus = typed.narrow(ms, VehicleStatus, ms.decode("cic.VehicleStatus", b""))
"""

BAD = """\
from odvd import default_message_set, typed
from odvd.types import opendlv_proxy, opendlv_system
from odvd.types.cic import NeighbourState, VehicleStatus

ms = default_message_set()
st = typed.decode(ms, VehicleStatus, b"")
st.latitud
st.whoami = 3
typed.new(ms, VehicleStatus, whoam="XC90")
typed.new(ms, VehicleStatus, latitude="57.7")
ns = typed.new(ms, NeighbourState, status=st)
ns.status = st
gs: opendlv_proxy.GroundSpeedReading = typed.decode(ms, opendlv_proxy.GroundSpeedRequest, b"")
typed.decode(ms, int, b"")
VehicleStatus(whoami="XC90")
reveal_type(typed.unpack(ms, opendlv_system.LogMessage, ms.envelope(st)))
"""


def test_mypy_strict_accepts_correct_use_and_reports_typos(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "good.py").write_text(GOOD)
    (tmp_path / "bad.py").write_text(BAD)
    monkeypatch.chdir(REPO)  # the odvd package as the working copy has it, not as installed
    stdout, stderr, _ = mypy.api.run(
        [
            "--config-file",
            str(PYPROJECT),
            "--strict",
            "--follow-imports=silent",
            "--no-error-summary",
            "--cache-dir",
            str(tmp_path / "cache"),
            "--hide-error-context",
            "--no-pretty",
            "odvd/types",
            "odvd/typed.py",
            "odvd/stubs.py",
            str(tmp_path / "good.py"),
            str(tmp_path / "bad.py"),
        ]
    )
    assert stderr == ""
    lines = [line.replace(str(tmp_path) + "/", "") for line in stdout.splitlines()]
    assert lines == [
        'bad.py:7: error: "VehicleStatus" has no attribute "latitud"; maybe "latitude"?  [attr-defined]',
        'bad.py:8: error: Incompatible types in assignment (expression has type "int", variable has type "str")  '
        "[assignment]",
        'bad.py:9: error: Unexpected keyword argument "whoam" for "new"; did you mean "whoami"?  [call-arg]',
        'bad.py:9: note: "new" defined in "odvd.typed"',
        'bad.py:10: error: Argument "latitude" to "new" has incompatible type "str"; expected "float"  [arg-type]',
        'bad.py:12: error: Property "status" defined in "NeighbourState" is read-only  [misc]',
        'bad.py:13: error: Incompatible types in assignment (expression has type "GroundSpeedRequest", variable has '
        'type "GroundSpeedReading")  [assignment]',
        'bad.py:13: note: Following member(s) of "GroundSpeedRequest" have conflicts:',
        'bad.py:13: note:     ODVD_ID: expected "Literal[1046]", got "Literal[1091]"',
        "bad.py:13: note:     ODVD_NAME: expected \"Literal['opendlv.proxy.GroundSpeedReading']\", got "
        "\"Literal['opendlv.proxy.GroundSpeedRequest']\"",
        'bad.py:14: error: Value of type variable "M" of "decode" cannot be "int"  [type-var]',
        'bad.py:15: error: Cannot instantiate protocol class "VehicleStatus"  [misc]',
        'bad.py:16: note: Revealed type is "odvd.types.opendlv_system.LogMessage"',
    ]


# --- the accessors on real messages ------------------------------------------------------------------


def test_new_decode_unpack_narrow_cls_of_round_trip() -> None:
    status = typed.new(ms, VehicleStatus, whoami="XC90", latitude=57.7, heading=1.25, localTimestamp=2**40)
    payload = ms.encode(typed.as_message(status))
    decoded = typed.decode(ms, VehicleStatus, payload)
    assert type(decoded) is ms.cls("cic.VehicleStatus")
    assert (decoded.whoami, decoded.latitude, decoded.heading, decoded.localTimestamp) == ("XC90", 57.7, 1.25, 2**40)
    assert ms.encode(typed.as_message(decoded)) == payload
    env = ms.envelope(typed.as_message(status), sender_stamp=7)
    assert ms.to_dict(typed.unpack(ms, VehicleStatus, env)) == ms.to_dict(typed.as_message(status))
    with pytest.raises(UnknownMessageError, match=r"dataType 7402, not cic.LinkStatus \(7405\)"):
        typed.unpack(ms, LinkStatus, env)
    assert typed.narrow(ms, VehicleStatus, ms.unpack(env)).whoami == "XC90"
    with pytest.raises(UnknownMessageError, match="cic.VehicleStatus is not cic.LinkStatus"):
        typed.narrow(ms, LinkStatus, typed.as_message(status))
    ns = typed.new(ms, NeighbourState, status={"whoami": "FH16"}, nodeId=2)
    assert typed.decode(ms, NeighbourState, ms.encode(typed.as_message(ns))).status.whoami == "FH16"
    link = typed.cls_of(ms, LinkStatus)(status=1, stateRtt=12.5)
    assert ms.name_of(typed.as_message(link)) == "cic.LinkStatus" and link.stateRtt == 12.5
    log = typed.from_dict(ms, opendlv_system.LogMessage, {"description": "hi"})
    assert log.level == 6  # the ODVD default
    frame_env = ms.decode_frame(ms.frame(typed.as_message(log)))[0]
    assert typed.unpack(ms, opendlv_system.LogMessage, frame_env).description == "hi"
    with pytest.raises(TypeError, match="keyword arguments only"):
        typed.new(ms, VehicleStatus, "XC90")  # type: ignore[call-arg]


def test_envelope_protocol_describes_the_cluon_envelope() -> None:
    env = typed.new(ms, cluon_data.Envelope, dataType=19, serializedData=b"\x01", sent={"seconds": 5})
    env.sent.microseconds = 9
    assert (env.sent.seconds, env.sent.microseconds, env.received.seconds) == (5, 9, 0)
    with pytest.raises(AttributeError):
        env.sent = env.received  # type: ignore[misc]  # what the read-only property stands for


_INT = {"int8": 8, "int16": 16, "int32": 32, "int64": 64, "uint8": 8, "uint16": 16, "uint32": 32, "uint64": 64}


def _values(name: str) -> st.SearchStrategy[dict[str, Any]]:
    """Field values of one message, nested ones as dicts, within the ranges of their ODVD types."""
    parts: dict[str, st.SearchStrategy[Any]] = {}
    for f in ms.spec(name).fields:
        if f.is_message:
            parts[f.name] = _values(f.type)
        elif f.type in _INT:
            bits = _INT[f.type]
            lo, hi = (0, 2**bits - 1) if f.type.startswith("u") else (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1)
            parts[f.name] = st.integers(lo, hi)
        elif f.type == "char":
            parts[f.name] = st.integers(0, 255)
        elif f.type in ("float", "double"):
            parts[f.name] = st.floats(allow_nan=False, width=32 if f.type == "float" else 64)
        elif f.type == "bool":
            parts[f.name] = st.booleans()
        elif f.type == "string":
            parts[f.name] = st.text(max_size=20)
        else:
            parts[f.name] = st.binary(max_size=20)
    return st.fixed_dictionaries({}, optional=parts)


def _case(name: str) -> st.SearchStrategy[tuple[str, dict[str, Any]]]:
    return st.tuples(st.just(name), _values(name))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(ms.names).flatmap(_case))
def test_typed_decode_round_trips_every_message(case: tuple[str, dict[str, Any]]) -> None:
    name, fields = case
    proto: Any = _protocol(name)
    msg = typed.new(ms, proto, **fields)
    payload = ms.encode(msg)
    decoded = typed.decode(ms, proto, payload)
    assert type(decoded) is ms.cls(name)
    assert ms.encode(decoded) == payload
    assert ms.to_dict(decoded) == ms.to_dict(msg)
    for field, value in fields.items():
        if not isinstance(value, dict):
            assert getattr(decoded, field) == value
    assert ms.to_dict(typed.unpack(ms, proto, ms.envelope(msg))) == ms.to_dict(msg)


# --- the generator on other specifications -----------------------------------------------------------

OTHER = r'''// A message in one namespace that nests one of another: the module imports its sibling.
message demo.a.Outer [id = 50] {
  demo.b.Inner inner [id = 9];   // a "quoted" word, a back\slash and "three quotes" """
  string url [id = 2, default = "http://example.com/x"];  // the URL's // is no comment
  uint8 level [default = 6];
  // above the field: a comment line that is long enough to be wrapped by the generator because it does not fit
  double x [id = 4];
}
message demo.b.Inner [id = 51] {
  bool ok [id = 1];
  char c [id = 2, default = 'A'];
}
message demo.b.AVeryLongMessageNameThatPushesTheOdvdNameLineOverTheLimitOfOneHundredTwenty [id = 52] {}
'''


def test_generator_output_for_other_specs_imports_and_is_ruff_clean(tmp_path: Path) -> None:
    spec = parse_odvd(OTHER, "other.odvd")
    files = generate_stubs([StubSource(spec, OTHER, "other.odvd")], command=["cic", "odvd", "stubs", "x"])
    assert sorted(files) == ["__init__.py", "cluon_data.py", "demo_a.py", "demo_b.py"]
    pkg = tmp_path / "otherstubs"
    pkg.mkdir()
    for name, text in files.items():
        (pkg / name).write_text(text)
    a = files["demo_a.py"]
    assert "from . import demo_b" in a and "def inner(self) -> demo_b.Inner:" in a
    assert "uint8 [id 1, implicit, default = 6]" in a and 'string [id = 2, default = "http://example.com/x"]' in a
    for args in (["check"], ["format", "--check"]):
        r = subprocess.run(
            [sys.executable, "-m", "ruff", *args, "--config", str(PYPROJECT), str(pkg)], capture_output=True, text=True
        )
        assert r.returncode == 0, r.stdout + r.stderr
    sys.path.insert(0, str(tmp_path))
    try:
        mod_a = importlib.import_module("otherstubs.demo_a")
        mod_b = importlib.import_module("otherstubs.demo_b")
        outer = mod_a.Outer
        assert typing.get_type_hints(outer.inner.fget)["return"] is mod_b.Inner
        assert outer.inner.__doc__ == r'demo.b.Inner [id = 9]: a "quoted" word, a back\slash and "three quotes" """'
        assert mod_b.Inner.ODVD_ID == 51 and mod_b.Inner.ODVD_NAME == "demo.b.Inner"
        assert "wrapped by the generator" in a and all(len(line) <= 120 for line in a.splitlines())
        other = MessageSet([spec])
        for name in other.names:
            module, cls = module_of(name)
            proto = getattr(importlib.import_module(f"otherstubs.{module}"), cls)
            assert proto.ODVD_NAME == name
    finally:
        sys.path.remove(str(tmp_path))
        for name in list(sys.modules):
            if name.startswith("otherstubs"):
                del sys.modules[name]


@pytest.mark.parametrize(
    ("text", "line", "reason"),
    [
        ("message Bare [id = 101] { int8 a; }", 1, "message Bare has no namespace"),
        ("message x.A [id = 101] {\n int8 from; }", 2, "field name 'from' cannot be declared"),
        ("message x.A [id = 101] {\n int8 float; }", 2, "field name 'float' cannot be declared"),
        ("message x.A [id = 101] { x.B B; }\nmessage x.B [id = 102] {}", 1, "field name 'B' cannot be declared"),
        ("message x.Protocol [id = 101] {}", 1, "message name 'Protocol' cannot be declared"),
        ("message a.b_c.X [id = 101] {}\nmessage a_b.c.Y [id = 102] {}", 2, "both map to module a_b_c"),
        ("message x.A [id = 101] { x.Nope n; }", 1, "unknown message type x.Nope"),
    ],
)
def test_generator_refuses_what_python_cannot_declare(text: str, line: int, reason: str) -> None:
    with pytest.raises(OdvdError, match=reason) as info:
        generate_stubs([StubSource(parse_odvd(text, "bad.odvd"), text, "bad.odvd")], command=["cic"])
    assert (info.value.source, info.value.line) == ("bad.odvd", line)
