"""One NMEA stream to two GNSS proxies, and what both put on OD4: the runner of test_opendlv_parity.py.

Runs inside a private network namespace (tests/support/netns.py): the real opendlv-device-gps-nmea joins the
group on the default interface and cannot be pinned to 127.0.0.1.  It

1. listens for OD4 on the plan's CID with a plain socket (libcluon's receiver rules: bound to the group,
   SO_REUSEADDR, joined on lo), so the source port of every datagram tells the two proxies apart;
2. serves NMEA over TCP on 127.0.0.1 and starts both proxies as TCP clients of it: ours
   (``cic gnss-proxy``) and theirs (the binary), with the sender stamps of the plan;
3. once both are connected, writes the plan's epochs to both clients at the plan's rate, one write per epoch,
   and notes the wall time of each write;
4. stops ours with SIGTERM, and theirs if it still runs, then writes one JSON report to ``out``.

Usage: python parity_peer.py PLAN.json OPENDLV_BINARY OUT.json   (PLAN: see test_opendlv_parity.py)
"""

from __future__ import annotations

import json
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from odvd import WireError, decode_frame, default_message_set
from odvd.session import OD4_PORT, group_address

CONNECT_TIMEOUT_S = 20.0
SETTLE_S = 0.5  # after both clients connected: their OD4 sessions are up before that
DRAIN_S = 0.6  # after the last epoch: what is in flight arrives
STOP_TIMEOUT_S = 10.0
MAX_DATAGRAM = 65535


class Recorder(threading.Thread):
    """Every OD4 datagram of one CID, with its arrival time and source port."""

    def __init__(self, cid: int) -> None:
        super().__init__(daemon=True)
        self.datagrams: list[tuple[float, int, bytes]] = []
        self.halt = threading.Event()
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((group_address(cid), OD4_PORT))
        mreq = struct.pack("=4s4s", socket.inet_aton(group_address(cid)), socket.inet_aton("127.0.0.1"))
        s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        s.settimeout(0.05)
        self.sock = s

    def run(self) -> None:
        while not self.halt.is_set():
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except TimeoutError:
                continue
            self.datagrams.append((time.time(), addr[1], data))
        self.sock.close()


def _accept(server: socket.socket, n: int, procs: dict[str, subprocess.Popen[bytes]]) -> list[socket.socket]:
    clients: list[socket.socket] = []
    server.settimeout(0.1)
    deadline = time.monotonic() + CONNECT_TIMEOUT_S
    while len(clients) < n:
        for name, p in procs.items():
            if p.poll() is not None:
                raise SystemExit(f"{name} ended (exit {p.returncode}) before connecting to the NMEA server")
        if time.monotonic() > deadline:
            raise SystemExit(f"only {len(clients)} of {n} proxies connected within {CONNECT_TIMEOUT_S} s")
        try:
            c, _ = server.accept()
        except TimeoutError:
            continue
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        clients.append(c)
    return clients


def _stop(p: subprocess.Popen[bytes]) -> int | None:
    """SIGTERM if it still runs; its exit code (negative: the signal that ended it)."""
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    return p.returncode


def main(plan_path: str, binary: str, out_path: str) -> None:
    plan = json.loads(Path(plan_path).read_text())
    cid, rate = int(plan["cid"]), float(plan["rate_hz"])
    work = Path(out_path).parent
    rec = Recorder(cid)
    rec.start()
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(4)
    port = server.getsockname()[1]
    logs = {name: open(work / f"{name}.stderr", "wb") for name in ("ours", "theirs")}  # noqa: SIM115
    procs = {
        "ours": subprocess.Popen(
            [
                sys.executable,
                "-m",
                "tools.cli",
                "gnss-proxy",
                f"--cid={cid}",
                f"--id={plan['ours_id']}",
                "--mcast-if=127.0.0.1",
                f"--nmea-tcp=127.0.0.1:{port}",
                f"--health-file={work / 'ours.health'}",
            ],
            stdout=subprocess.DEVNULL,
            stderr=logs["ours"],
        ),
        "theirs": subprocess.Popen(
            [binary, f"--cid={cid}", f"--id={plan['theirs_id']}", "--nmea_ip=127.0.0.1", f"--nmea_port={port}"],
            stdout=subprocess.DEVNULL,
            stderr=logs["theirs"],
        ),
    }
    writes: list[float] = []
    failed = False
    try:
        clients = _accept(server, 2, procs)
        time.sleep(SETTLE_S)
        start = time.monotonic()
        for i, epoch in enumerate(plan["epochs"]):
            delay = start + i / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            data = epoch["data"].encode("ascii")
            writes.append(time.time())
            for c in list(clients):
                try:
                    c.sendall(data)
                except OSError:  # a proxy that died (theirs, on purpose, near the end of the plan)
                    clients.remove(c)
                    c.close()
        time.sleep(DRAIN_S)
    except BaseException:
        failed = True
        raise
    finally:
        rcs = {"ours": _stop(procs["ours"]), "theirs": _stop(procs["theirs"])}
        rec.halt.set()
        rec.join()
        server.close()
        for fh in logs.values():
            fh.close()
        if failed:
            for name in logs:
                print(
                    f"--- {name} (exit {rcs[name]}):",
                    (work / f"{name}.stderr").read_text(errors="replace")[-2000:],
                    file=sys.stderr,
                )
    ms = default_message_set()
    frames: list[dict[str, Any]] = []
    for t, src_port, data in rec.datagrams:
        try:
            env = decode_frame(data)
            msg = ms.to_dict(ms.unpack(env))
        except WireError as exc:  # reported, and the test fails on it
            frames.append({"recv": t, "src_port": src_port, "error": f"{type(exc).__name__}: {exc}", "hex": data.hex()})
            continue
        frames.append(
            {
                "recv": t,
                "src_port": src_port,
                "dataType": env.data_type,
                "senderStamp": env.sender_stamp,
                "sent_us": env.sent.to_micros(),
                "sample_us": env.sample.to_micros(),
                "received_us": env.received.to_micros(),
                "payload": env.payload.hex(),
                "message": msg,
            }
        )
    report = {
        "writes": writes,
        "frames": frames,
        "returncodes": rcs,
        "stderr": {name: (work / f"{name}.stderr").read_text(errors="replace")[-4000:] for name in logs},
    }
    Path(out_path).write_text(json.dumps(report))


if __name__ == "__main__":
    if len(sys.argv) != 4:
        raise SystemExit(__doc__)
    main(*sys.argv[1:])
