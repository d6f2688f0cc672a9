"""can_alert: puts the detector's decisions on the CAN bus as NLOS_ALERT / NLOS_STATUS.

Subscribes ``nlos/detection``; sends NLOS_ALERT at the DBC's cycle time
(10 Hz) and at once on a level change, NLOS_STATUS at its cycle time, and
publishes ``nlos/can_status``. The decisions (UNAVAILABLE when blind, fault
bits, counters, CRC) are `vehicle_nlos.can.alerts.CanAlertLogic`; this shell
owns the bus (`ResilientSender`: failures never stop the pipeline) and the
optional candump ``-L`` log of every frame that went out, stamped with the
drive time of the camera frame it reports (a periodic frame with no camera
frame in the last half cycle, as from a silent camera, a drive below 20 fps
or at startup, with its tick time: `vehicle_nlos.can.alerts`); two replays give
identical logs. Live the stamps are the monotonic clock's, the cameras' time base.
"""

from __future__ import annotations

import weakref
from pathlib import Path

import can

from vehicle_nlos.can.alerts import ALERT, STATUS, AlertConfig, CanAlertLogic
from vehicle_nlos.can.bus import REFUSED_INTERFACES, ResilientSender, configured_channel, open_bus
from vehicle_nlos.can.codec import Codec
from vehicle_nlos.errors import ConfigError
from vehicle_nlos.msgs import Detection
from vehicle_nlos.runtime import Node, Param

# per executor (one run), the CAN logs its can_alert nodes have opened
_LOGS_OPENED: weakref.WeakKeyDictionary[object, set[Path]] = weakref.WeakKeyDictionary()


class CanAlert(Node):
    """NLOS_ALERT / NLOS_STATUS sender. Cycle times come from the DBC (the contract)."""

    PARAMS = {
        "interface": Param("virtual", "python-can interface ('' = python-can config: can.rc, CAN_INTERFACE)",
                           choices=("", *sorted(set(can.VALID_INTERFACES) - set(REFUSED_INTERFACES)))),
        "channel": Param("", "python-can channel, e.g. can0 ('' = python-can config / interface default)"),
        "bitrate": Param(0, "bit rate in bit/s (0 = python-can config: can.rc / CAN_BITRATE, else the interface "
                         "default)", min=0, max=8_000_000),
        "can_log": Param("", "write every frame sent to this candump -L log ('' = none)"),
        "detection_timeout_s": Param(0.2, "no detection for this long (or 2.5 frame spacings, if longer) -> "
                                     "UNAVAILABLE", min=0.01, max=10.0),
        "fault_hold_s": Param(0.5, "FAULT_CAN_SEND held after a send failure (meanwhile UNAVAILABLE instead of CLEAR)", min=0.0, max=60.0),
        "send_timeout_s": Param(0.005, "how long one send may block on a full transmit buffer", min=0.0, max=1.0),
        "nominal_rate_hz": Param(0.0, "expected frame rate for FAULT_RATE_LOW (0 = the highest measured over "
                                 "a full 1 s window)", min=0.0, max=1000.0),
        "rate_low_fraction": Param(0.7, "FAULT_RATE_LOW while the frame rate is below this fraction of the "
                                   "nominal rate", min=0.0, max=1.0),
    }

    def check(self) -> None:
        if self.param("can_log") and Path(self.param("can_log")).suffix != ".log":
            raise self.param_error("can_log", repr(self.param("can_log")), "a candump -L file, ending in .log")

    def on_start(self) -> None:
        self.check()
        codec = Codec()
        iface, channel, bitrate = self.param("interface"), self.param("channel"), self.param("bitrate")
        self.writer = self._open_log(self.param("can_log"), configured_channel(iface, channel))
        self.sender = ResilientSender(lambda: open_bus(iface, channel, bitrate),
                                      send_timeout_s=self.param("send_timeout_s"), log=self.log)
        config = AlertConfig(detection_timeout_s=self.param("detection_timeout_s"),
                             fault_hold_s=self.param("fault_hold_s"), nominal_rate_hz=self.param("nominal_rate_hz"),
                             rate_low_fraction=self.param("rate_low_fraction"))
        self.logic = CanAlertLogic(codec, self._transmit, config)
        self.pub = self.create_publisher("nlos/can_status")
        self.create_subscription("nlos/detection", self.on_detection)
        self.create_timer(codec.message(ALERT).cycle_time / 1000.0, self.on_alert_tick)
        self.create_timer(codec.message(STATUS).cycle_time / 1000.0, self.on_status_tick)

    def on_detection(self, msg: Detection) -> None:
        self.logic.on_detection(msg, self.now())

    def on_alert_tick(self) -> None:
        now = self.now()
        self.logic.on_alert_tick(now)
        self.pub.publish(self.logic.status(now))

    def on_status_tick(self) -> None:
        self.logic.on_status_tick(self.now())

    def _transmit(self, frame: can.Message, now: float) -> bool:
        if not self.sender.send(frame, now):
            return False
        if self.writer is not None:
            self.writer.on_message_received(frame)
        return True

    def _open_log(self, path: str, channel: str) -> can.CanutilsLogWriter | None:
        if not path:
            return None
        target = Path(path)
        opened = _LOGS_OPENED.setdefault(self._require_host(), set())
        again = target.resolve() in opened  # a respawn in the same run: go on with the log, not over it
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            writer = can.CanutilsLogWriter(target, channel=channel, append=again)
            opened.add(target.resolve())
            return writer
        except OSError as exc:
            raise ConfigError(f"cannot write the CAN log: {exc.strerror or exc}", file=target, key="can_log") from None

    def on_stop(self) -> None:
        try:
            if getattr(self, "writer", None) is not None:
                self.writer.stop()
        except OSError as exc:  # a full disk fails the log's last flush: say so, and still close the bus
            self.log.error("cannot finish the CAN log %s: %s", self.param("can_log"), exc.strerror or exc)
        finally:
            if getattr(self, "sender", None) is not None:
                self.sender.close()


NODE = CanAlert
