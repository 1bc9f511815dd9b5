"""A vehicle LAN recorded by libcluon: run inside a private network namespace (tests/support/netns.py).

    python cluon_lan.py PYCLUON_BIN OUT_DIR CID=SOURCE.rec [CID=SOURCE.rec ...]

For every CID: libcluon's ``cluon-OD4toStdout --cid=CID > OUT_DIR/CID-<cid>-recording-....rec`` (the name
vehicle-view gives a recording), then, once it records (probe LogMessages until its file grows), ``cic od4
replay --cid CID --nodelay SOURCE.rec`` puts the source recording's envelopes on that OD4 session.  Prints one
JSON object: ``{cid: {"recording": file, "probes": LogMessages sent before the replay}}``.
"""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

from odvd import default_message_set
from odvd.session import OD4Session

READY_TIMEOUT_S = 10.0
PROBE_S = 0.05
REPLAY_TIMEOUT_S = 120.0


async def _wait_recording(cid: int, rec: Path) -> int:
    """Send probe LogMessages on ``cid`` until the recorder has written one; returns how many went out."""
    ms = default_message_set()
    sent = 0
    async with OD4Session(cid, mcast_if="127.0.0.1") as od4:
        t0 = time.monotonic()
        while rec.stat().st_size == 0:
            if time.monotonic() - t0 > READY_TIMEOUT_S:
                raise SystemExit(f"cluon-OD4toStdout --cid={cid} recorded nothing in {READY_TIMEOUT_S:g} s")
            od4.send(ms.new("opendlv.system.LogMessage", level=6, description="probe"), sender_stamp=99)
            sent += 1
            await asyncio.sleep(PROBE_S)
        await asyncio.sleep(0.2)  # probes still on their way are recorded before the replay starts
    return sent


def main(argv: list[str]) -> int:
    pycluon_bin, out = Path(argv[0]), Path(argv[1])
    pairs = [(int(c), Path(f)) for c, f in (a.split("=", 1) for a in argv[2:])]
    out.mkdir(parents=True, exist_ok=True)
    recorders: list[tuple[int, Path, subprocess.Popen[bytes]]] = []
    result: dict[str, dict[str, object]] = {}
    try:
        for cid, _ in pairs:
            rec = out / f"CID-{cid}-recording-2026-01-01_120000.rec"
            with open(rec, "wb") as fh:
                proc = subprocess.Popen([str(pycluon_bin / "cluon-OD4toStdout"), f"--cid={cid}"], stdout=fh)
            recorders.append((cid, rec, proc))
        for cid, rec, _ in recorders:
            result[str(cid)] = {"recording": str(rec), "probes": asyncio.run(_wait_recording(cid, rec))}
        for cid, src in pairs:
            cmd = [sys.executable, "-m", "tools.cli", "od4", "replay", "--cid", str(cid), "--nodelay", str(src)]
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=REPLAY_TIMEOUT_S)
            if r.returncode != 0:
                raise SystemExit(f"cic od4 replay on CID {cid}: exit {r.returncode}: {r.stderr}")
            result[str(cid)]["replay"] = r.stderr.strip()
        time.sleep(0.5)  # the last datagrams reach the recorders
    finally:
        for _, _, proc in recorders:
            proc.send_signal(signal.SIGTERM)
        for _, _, proc in recorders:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
