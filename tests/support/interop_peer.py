"""Both peers in one process, run inside a private network namespace: our OD4Session and pycluon's (libcluon).

Prints one JSON object with what each side received from the other.  pycluon cannot pin an interface,
which is why this runs under ``unshare -n`` (tests/support/netns.py); TZ must be UTC (pycluon quirk).
"""

from __future__ import annotations

import asyncio
import datetime
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import pycluon
from pycluon.importer import import_odvd

from odvd import DEFAULT_ODVD_FILES, TimeStamp, default_message_set
from odvd.session import OD4Session


def load_pycluon_classes() -> dict[str, type]:
    tmp = Path(tempfile.mkdtemp())
    classes: dict[str, type] = {}
    for path in DEFAULT_ODVD_FILES:
        target = tmp / path.name.replace("-", "_")
        shutil.copy(path, target)
        module = import_odvd(str(target))
        for name in dir(module):
            if not name.startswith("_"):
                classes[name] = getattr(module, name)
    return classes


async def main(cid: int) -> dict[str, object]:
    ms = default_message_set()
    pb = load_pycluon_classes()
    from_ours: list[dict[str, object]] = []

    def delegate(env: pycluon.Envelope) -> None:
        from_ours.append(
            {
                "dataType": env.data_type,
                "senderStamp": env.sender_stamp,
                "payload": env.serialized_data.hex(),
                "sent": env.sent_at.timestamp(),
                "sample": env.sampled_at.timestamp(),
            }
        )

    ref = pycluon.OD4Session(cid, delegate)
    from_ref: list[dict[str, object]] = []
    async with OD4Session(cid, mcast_if="127.0.0.1") as ours:
        ours.on_envelope(
            lambda env: from_ref.append(
                {
                    "dataType": env.data_type,
                    "senderStamp": env.sender_stamp,
                    "payload": env.payload.hex(),
                    "sent": env.sent.to_float(),
                    "sample": env.sample.to_float(),
                    "message": ms.to_dict(ms.unpack(env)),
                }
            )
        )
        await asyncio.sleep(0.2)
        sent_by_ours = [
            ours.send(
                ms.new("opendlv.proxy.GeodeticWgs84Reading", latitude=57.7, longitude=11.9),
                sender_stamp=3,
                sample=TimeStamp(1704067200, 100000),
            ),
            ours.send(
                ms.new(
                    "cic.VehicleStatus",
                    whoami="XC90",
                    vehicleType=1,
                    automation=1,
                    latitude=57.78,
                    longitude=12.78,
                    speedLongitudinal=9.7,
                    pathPosition=-235.0,
                    localSequence=42,
                    localTimestamp=-5,
                    inputsStale=True,
                ),
                sender_stamp=2,
            ),
            ours.send(ms.new("opendlv.proxy.SwitchStateReading", state=-300), sender_stamp=1),
        ]
        # libcluon -> ours: payloads from pycluon's own generated classes.
        payloads = [
            (19, pb["opendlv_proxy_GeodeticWgs84Reading"](latitude=1.25, longitude=-2.5).SerializeToString(), 7),
            (7402, pb["cic_VehicleStatus"](whoami="FH16", localSequence=9, length=7.8).SerializeToString(), 1),
            (1103, pb["opendlv_system_LogMessage"](description="hello").SerializeToString(), 0),
        ]
        for data_type, payload, stamp in payloads:
            env = pycluon.Envelope()
            env.data_type = data_type
            env.serialized_data = payload
            env.sender_stamp = stamp
            env.sent_at = datetime.datetime(2024, 1, 1, 0, 0, 1, 250000)
            env.sampled_at = datetime.datetime(2024, 1, 1, 0, 0, 0, 500000)
            ref.send(env)
        deadline = time.monotonic() + 3.0
        while (len(from_ours) < 3 or len(from_ref) < 3) and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
    # pycluon's session hands back the frames it sent itself (its send socket is not the one libcluon filters).
    own = {(dt, stamp, payload.hex()) for dt, payload, stamp in payloads}
    from_ours = [m for m in from_ours if (m["dataType"], m["senderStamp"], m["payload"]) not in own]
    decoded_by_ref = []
    for item in from_ours:
        cls_name = ms.name_of(int(item["dataType"])).replace(".", "_")  # type: ignore[arg-type]
        m = pb[cls_name].FromString(bytes.fromhex(str(item["payload"])))
        decoded_by_ref.append({f.name: v for f, v in m.ListFields()})
    return {
        "from_ours": from_ours,
        "decoded_by_ref": decoded_by_ref,
        "sent_by_ours": [
            {
                "dataType": e.data_type,
                "senderStamp": e.sender_stamp,
                "payload": e.payload.hex(),
                "sent": e.sent.to_float(),
                "sample": e.sample.to_float(),
            }
            for e in sent_by_ours
        ],
        "from_ref": from_ref,
    }


if __name__ == "__main__":
    print(json.dumps(asyncio.run(main(int(sys.argv[1]))), default=str))
