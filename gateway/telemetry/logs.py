"""The daemon's log lines (interfaces §11): to stderr, and to `paths.log_dir` if set.

Under systemd, stderr is the journal, which stamps every line itself: a line of ours
carries no timestamp then, and starts with the syslog priority (`<3>`), which journald
turns into the entry's priority (`journalctl -p warning` works). systemd says stderr is
the journal by setting `JOURNAL_STREAM` to the stream's device and inode
(systemd.exec(5)); a stderr redirected elsewhere by the unit does not match and keeps
its timestamps.
"""

from __future__ import annotations

import logging
import logging.handlers
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import TextIO

from config.loader import LoadedConfig
from gateway import __version__

STAMPED_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
JOURNAL_FORMAT = "<%(syslog_priority)d>%(levelname)s %(name)s: %(message)s"

# logging's levels as syslog priorities (sd-daemon(3): <3> error, <4> warning, ...).
_SYSLOG_PRIORITY = {
    logging.CRITICAL: 2,
    logging.ERROR: 3,
    logging.WARNING: 4,
    logging.INFO: 6,
    logging.DEBUG: 7,
}


def writes_to_journal(stream: TextIO, environ: Mapping[str, str]) -> bool:
    """True when `stream` is the journal stream systemd connected (JOURNAL_STREAM)."""
    device, _, inode = environ.get("JOURNAL_STREAM", "").partition(":")
    try:
        status = os.fstat(stream.fileno())
        return (status.st_dev, status.st_ino) == (int(device), int(inode))
    except (ValueError, OSError):
        # Not set, not numbers, or a stream without a descriptor (a test's StringIO).
        return False


class JournalFormatter(logging.Formatter):
    """No timestamp (journald has one), the syslog priority first."""

    def __init__(self) -> None:
        super().__init__(JOURNAL_FORMAT)

    def format(self, record: logging.LogRecord) -> str:
        record.syslog_priority = _SYSLOG_PRIORITY.get(
            record.levelno, 3 if record.levelno > logging.WARNING else 6
        )
        return super().format(record)


def setup_logging(
    level: str,
    log_dir: str,
    *,
    stream: TextIO | None = None,
    environ: Mapping[str, str] | None = None,
) -> None:
    """The root logger at `level` (a name of `gateway.cli.parser.LOG_LEVELS`)."""
    out = sys.stderr if stream is None else stream
    env = os.environ if environ is None else environ
    console = logging.StreamHandler(out)
    console.setFormatter(
        JournalFormatter() if writes_to_journal(out, env) else logging.Formatter(STAMPED_FORMAT)
    )
    handlers: list[logging.Handler] = [console]
    if log_dir:
        directory = Path(log_dir)
        directory.mkdir(parents=True, exist_ok=True)
        # Watched: logrotate moves the file away and the next line opens a new one.
        file_handler = logging.handlers.WatchedFileHandler(directory / "rodfeed.log")
        file_handler.setFormatter(logging.Formatter(STAMPED_FORMAT))
        handlers.append(file_handler)
    logging.basicConfig(level=level.upper(), handlers=handlers, force=True)


def startup_lines(layers: LoadedConfig) -> list[str]:
    """What `rodfeed run` says first, one line each (interfaces §11); the model's line
    comes from `model_line` once the service has read it."""
    config = layers.config
    can, robot, mqtt = config.can, config.robot, config.mqtt
    if mqtt.enabled:
        security = "TLS" if mqtt.tls else "no TLS"
        if mqtt.tls and mqtt.cert_file:
            security = "mutual TLS"
        user = f", user {mqtt.username}" if mqtt.username else ""
        broker = f"MQTT broker {mqtt.host}:{mqtt.port} ({security}{user})"
    else:
        broker = "MQTT off ([mqtt] enabled = false)"
    lines = [
        f"rodfeed {__version__}, rig {config.rig_id} ({config.rig.model})",
        f"configuration: {', '.join(layers.sources)}",
        f"CAN: interface {can.interface}, channel {can.channel}, {can.bitrate} bit/s",
        f"robot: {robot.host}, status port {robot.status_port}, Modbus TCP port "
        f"{robot.modbus_port} (unit {robot.modbus_unit})",
        broker,
        f"state directory: {config.paths.state_dir}",
    ]
    spark = config.sparkplug
    if spark.enabled:
        # Said only when on: a Sparkplug node is an integration some rigs have.
        host = f", primary host {spark.primary_host_id}" if spark.primary_host_id else ""
        lines.insert(
            5,
            f"Sparkplug B: broker {spark.host}:{spark.port} ({'TLS' if spark.tls else 'no TLS'}), "
            f"spBv1.0/{spark.group_id}/…/{spark.edge_node_id or config.rig_id}{host}, "
            f"commands {'allowed' if spark.allow_commands else 'abort only'}",
        )
    return lines


def model_line(info: Mapping[str, object] | None, problem: str | None) -> str:
    """The model in use (path, method, id), or none and why."""
    if info is None:
        return f"model: none ({problem})"
    return f"model: {info['path']}, method {info['method']}, id {info['id']}"
