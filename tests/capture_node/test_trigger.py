"""USB trigger through a fake pyusb backend (the real pyusb code path down to the backend)."""
import errno
import time

import pytest

usb = pytest.importorskip("usb")
import usb.backend  # noqa: E402
import usb.core  # noqa: E402

from common.errors import DeviceError  # noqa: E402
from capture_node.trigger import Trigger, TriggerThread  # noqa: E402


class _D:
    def __init__(self, **kw):
        self.__dict__.update(kw)


class FakeBackend(usb.backend.IBackend):
    """One HID-like device with an interrupt IN endpoint 0x81 delivering queued reports."""

    def __init__(self, vid=0x16C0, pid=0x05DF, reports=(), deny=False, gone_after=None):
        self.vid, self.pid = vid, pid
        self.reports = list(reports)
        self.deny = deny
        self.gone_after = gone_after
        self.reads = 0
        self.dev = object()
        self.config = 0

    def enumerate_devices(self):
        yield self.dev

    def get_device_descriptor(self, dev):
        return _D(bLength=18, bDescriptorType=1, bcdUSB=0x200, bDeviceClass=0, bDeviceSubClass=0,
                  bDeviceProtocol=0, bMaxPacketSize0=8, idVendor=self.vid, idProduct=self.pid,
                  bcdDevice=0x100, iManufacturer=0, iProduct=0, iSerialNumber=0,
                  bNumConfigurations=1, address=5, bus=1, port_number=2, port_numbers=(2,),
                  speed=2)

    def get_configuration_descriptor(self, dev, config):
        return _D(bLength=9, bDescriptorType=2, wTotalLength=34, bNumInterfaces=1,
                  bConfigurationValue=1, iConfiguration=0, bmAttributes=0x80, bMaxPower=50,
                  extra_descriptors=[])

    def get_interface_descriptor(self, dev, intf, alt, config):
        return _D(bLength=9, bDescriptorType=4, bInterfaceNumber=0, bAlternateSetting=0,
                  bNumEndpoints=1, bInterfaceClass=3, bInterfaceSubClass=0,
                  bInterfaceProtocol=0, iInterface=0, extra_descriptors=[])

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        return _D(bLength=7, bDescriptorType=5, bEndpointAddress=0x81, bmAttributes=0x03,
                  wMaxPacketSize=8, bInterval=1, bRefresh=0, bSynchAddress=0,
                  extra_descriptors=[])

    def open_device(self, dev):
        if self.deny:
            raise usb.core.USBError("Access denied (insufficient permissions)", -3, errno.EACCES)
        return object()

    def close_device(self, handle):
        pass

    def set_configuration(self, handle, value):
        self.config = value

    def get_configuration(self, handle):
        return self.config or 1

    def claim_interface(self, handle, intf):
        pass

    def release_interface(self, handle, intf):
        pass

    def is_kernel_driver_active(self, handle, intf):
        return False

    def intr_read(self, handle, ep, intf, buff, timeout):
        self.reads += 1
        if self.gone_after is not None and self.reads > self.gone_after:
            raise usb.core.USBError("No such device", -4, errno.ENODEV)
        if not self.reports:
            raise usb.core.USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)
        rep = self.reports.pop(0)
        for i, b in enumerate(rep):
            buff[i] = b
        return len(rep)


def test_press_edges_are_counted_once():
    be = FakeBackend(reports=[[0] * 8, [1, 0, 0, 0, 0, 0, 0, 0], [1] + [0] * 7, [0] * 8,
                              [0, 2] + [0] * 6])
    t = Trigger(0x16C0, 0x05DF, backend=be, timeout_ms=1)
    got = [t.poll() for _ in range(7)]
    assert got == [False, True, False, False, True, False, False]
    assert t.presses == 2


def test_missing_device_names_udev_rule():
    be = FakeBackend(vid=0x1234, pid=0x5678)
    with pytest.raises(DeviceError, match="99-lumocap-trigger.rules") as ei:
        Trigger(0x16C0, 0x05DF, backend=be)
    assert "not found" in str(ei.value)


def test_permission_denied_names_udev_rule():
    be = FakeBackend(deny=True)
    with pytest.raises(DeviceError, match="permission denied.*99-lumocap-trigger.rules"):
        Trigger(0x16C0, 0x05DF, backend=be)


def test_device_gone_raises_device_error():
    be = FakeBackend(reports=[[0] * 8], gone_after=1)
    t = Trigger(0x16C0, 0x05DF, backend=be, timeout_ms=1)
    assert t.poll() is False
    with pytest.raises(DeviceError, match="gone"):
        t.poll()


def test_trigger_thread_reports_presses_and_reopens():
    backends = [FakeBackend(reports=[[0] * 8, [1] * 8], gone_after=2),
                FakeBackend(reports=[[0] * 8, [1] * 8])]

    def opener():
        if not backends:
            raise DeviceError("no more")
        return Trigger(0x16C0, 0x05DF, backend=backends.pop(0), timeout_ms=1)

    th = TriggerThread(opener, retry_s=0.01)
    try:
        end = time.monotonic() + 3.0
        fired = 0
        while time.monotonic() < end and fired < 2:
            fired += th.fired()
            time.sleep(0.005)
        assert fired == 2
        assert th.presses == 2
    finally:
        th.close()
