"""CAN for the device services: the DBC signal mapping (:mod:`.mapping`, pure), one python-can bus for an
asyncio service (:mod:`.port`), the command-line flags that configure both (:mod:`.flags`), and the
``udp_loopback`` python-can back-end that keeps the local demo's CAN on this host (:mod:`.loopback`)."""
