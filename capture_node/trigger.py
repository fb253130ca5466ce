"""USB push-button trigger / sync box (pyusb), thesis B.1.1.

When the trigger fires, every capture node stamps its frame counter at that moment into the
``trigger`` field of its ``dots`` messages; the reconstruct node aligns the cameras' counters by
it.  The device is found by vendor/product id (studio config ``[trigger]``); its first interrupt
IN endpoint is polled, and a report with any non-zero byte is "pressed": the trigger fires on
the released -> pressed edge.

A missing device or a permission error is a :class:`common.errors.DeviceError` that names the
udev rule shipped in ``deploy/99-lumocap-trigger.rules``.
"""
from __future__ import annotations

import errno as _errno
import logging
import threading
import time

from common.errors import DeviceError

log = logging.getLogger(__name__)

UDEV_RULE = "deploy/99-lumocap-trigger.rules"
_INSTALL = (f"install the udev rule {UDEV_RULE} (sudo cp {UDEV_RULE} /etc/udev/rules.d/ && "
            "sudo udevadm control --reload-rules && sudo udevadm trigger), then replug the "
            "device")
POLL_TIMEOUT_MS = 20
RETRY_S = 2.0


class Trigger:
    """One USB trigger device.

    Parameters
    ----------
    vendor_id, product_id : int
    backend : pyusb backend or None (default: libusb), a fake one in the tests
    timeout_ms : int
        Timeout of one interrupt read.
    """

    def __init__(self, vendor_id: int, product_id: int, backend=None,
                 timeout_ms: int = POLL_TIMEOUT_MS):
        import usb.core
        import usb.util

        self.usb = usb
        self.vid, self.pid = int(vendor_id), int(product_id)
        self.name = f"USB trigger {self.vid:04x}:{self.pid:04x}"
        self.timeout_ms = int(timeout_ms)
        self.pressed_state = False
        self.presses = 0
        try:
            dev = usb.core.find(idVendor=self.vid, idProduct=self.pid, backend=backend)
        except usb.core.NoBackendError:
            raise DeviceError(f"{self.name}: no libusb backend (install libusb-1.0)") from None
        if dev is None:
            raise DeviceError(f"{self.name}: not found (is it plugged in? check `lsusb`; the "
                              f"[trigger] vendor_id/product_id of the studio config; {_INSTALL})")
        self.dev = dev
        try:
            try:
                if dev.is_kernel_driver_active(0):
                    dev.detach_kernel_driver(0)
            except (NotImplementedError, usb.core.USBError):
                pass
            dev.set_configuration()
            cfg = dev.get_active_configuration()
            intf = cfg[(0, 0)]
            ep = usb.util.find_descriptor(
                intf, custom_match=lambda e: (
                    usb.util.endpoint_direction(e.bEndpointAddress) == usb.util.ENDPOINT_IN
                    and usb.util.endpoint_type(e.bmAttributes) == usb.util.ENDPOINT_TYPE_INTR))
        except usb.core.USBError as e:
            raise self._error(e) from None
        if ep is None:
            raise DeviceError(f"{self.name}: no interrupt IN endpoint on interface 0")
        self.ep = ep

    def _error(self, e) -> DeviceError:
        if getattr(e, "errno", None) in (_errno.EACCES, _errno.EPERM):
            return DeviceError(f"{self.name}: permission denied ({e}); {_INSTALL}")
        if getattr(e, "errno", None) in (_errno.ENODEV, _errno.ENOENT, _errno.EIO):
            return DeviceError(f"{self.name}: device gone ({e})")
        return DeviceError(f"{self.name}: USB error ({e})")

    def poll(self) -> bool:
        """Read one report (waiting at most ``timeout_ms``); True on a released->pressed edge.

        Raises
        ------
        DeviceError
            The device went away or refused access.
        """
        usb = self.usb
        try:
            data = self.dev.read(self.ep.bEndpointAddress, self.ep.wMaxPacketSize,
                                 timeout=self.timeout_ms)
        except usb.core.USBTimeoutError:
            return False
        except usb.core.USBError as e:
            if getattr(e, "errno", None) == _errno.ETIMEDOUT:
                return False
            raise self._error(e) from None
        pressed = any(int(b) != 0 for b in data)
        edge = pressed and not self.pressed_state
        self.pressed_state = pressed
        if edge:
            self.presses += 1
        return edge

    def close(self) -> None:
        try:
            self.usb.util.dispose_resources(self.dev)
        except Exception:  # pragma: no cover - best effort on shutdown
            pass


class TriggerThread:
    """Polls a trigger in the background so that the capture loop never waits on USB.

    ``fired()`` returns True once per press (consumed).  A lost device is reopened every
    ``RETRY_S``; ``error`` holds the last problem (for the status stream).
    """

    def __init__(self, opener, retry_s: float = RETRY_S):
        self._opener = opener
        self._retry_s = retry_s
        self._fired = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.error = ""
        self.presses = 0
        self.trigger = None
        self._thread = threading.Thread(target=self._run, name="trigger", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if self.trigger is None:
                try:
                    self.trigger = self._opener()
                    self.error = ""
                except DeviceError as e:
                    if str(e) != self.error:
                        log.error("%s", e)
                    self.error = str(e)
                    self._stop.wait(self._retry_s)
                    continue
            try:
                if self.trigger.poll():
                    with self._lock:
                        self._fired += 1
                        self.presses += 1
            except DeviceError as e:
                log.error("%s", e)
                self.error = str(e)
                self.trigger.close()
                self.trigger = None
                self._stop.wait(self._retry_s)

    def fired(self) -> bool:
        with self._lock:
            if self._fired:
                self._fired = 0
                return True
        return False

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        if self.trigger is not None:
            self.trigger.close()


def wait_press(trigger: Trigger, timeout_s: float) -> bool:
    """Block until a press or ``timeout_s`` (a helper for setup scripts)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if trigger.poll():
            return True
    return False
