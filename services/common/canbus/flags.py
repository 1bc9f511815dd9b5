"""The command-line flags of a CAN bus and its signal mapping, shared by can-proxy, actuation and vehicle-sim."""

from __future__ import annotations

import argparse

from services.common.canbus.mapping import CanMapping, MappingError
from services.common.canbus.port import CanBusConfig, CanConfigError, parse_can_options
from services.common.runtime import ConfigError

__all__ = ["add_can_args", "can_config_from_args", "mapping_from_args"]


def add_can_args(
    p: argparse.ArgumentParser, *, default_interface: str = "socketcan", default_channel: str = "can0"
) -> None:
    g = p.add_argument_group("CAN bus")
    g.add_argument(
        "--can-interface",
        default=default_interface,
        help=f"python-can interface: socketcan, udp_multicast, virtual, pcan, ... (default {default_interface})",
    )
    g.add_argument(
        "--can-channel",
        default=default_channel,
        help=f"channel: can0 / vcan0 for socketcan, a multicast group for udp_multicast (default {default_channel})",
    )
    g.add_argument("--bitrate", type=int, default=None, help="bit rate, for interfaces that set it")
    g.add_argument(
        "--can-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="other keyword argument of the python-can interface (repeatable), e.g. port=43114",
    )
    g.add_argument(
        "--can-mapping",
        default=None,
        help="signal mapping YAML (default: the packaged services/common/dbc/cic-mapping.yaml)",
    )
    g.add_argument("--dbc", default=None, help="DBC file (default: the one the mapping names)")


def can_config_from_args(args: argparse.Namespace) -> CanBusConfig:
    try:
        options = parse_can_options(args.can_option)
    except CanConfigError as exc:
        raise ConfigError(str(exc)) from exc
    if args.bitrate is not None and args.bitrate <= 0:
        raise ConfigError(f"--bitrate must be positive, got {args.bitrate}")
    return CanBusConfig(interface=args.can_interface, channel=args.can_channel, bitrate=args.bitrate, options=options)


def mapping_from_args(args: argparse.Namespace) -> CanMapping:
    try:
        return CanMapping.load(args.can_mapping, dbc=args.dbc)
    except MappingError as exc:
        raise ConfigError(str(exc)) from exc
