"""PI's own PIPython drives the C-887 mock over TCP (PISocket) and over the pty (PISerial)."""

import pytest
from pipython import GCSDevice, GCSError, pitools
from pipython.pidevice.interfaces.piserial import PISerial
from pipython.pidevice.interfaces.pisocket import PISocket

from mocks.hexapod import HexapodMock

TIMEOUT_MS = 1000  # PIPython's default 7 s would make each silent failure slow


@pytest.fixture
def mock():
    m = HexapodMock(serial=True, reference_time_s=0.05)
    m.start()
    yield m
    m.close()


@pytest.fixture(params=["tcp", "serial"])
def dev(request, mock):
    if request.param == "tcp":
        gateway = PISocket(host="127.0.0.1", port=mock.port)
    else:
        gateway = PISerial(port=mock.serial_path, baudrate=115200)
    gateway.settimeout(TIMEOUT_MS)
    # the context exit also unregisters PIPython's class-level connection callback, which
    # would otherwise re-probe this closed device whenever a later gateway connects
    with GCSDevice(gateway=gateway) as device:
        yield device
    # GCSDevice.__del__ closes again and PISocket.close() then raises EBADF from the garbage
    # collector (a PIPython quirk: its __del__ closes again); make the second close a no-op
    gateway.close = lambda: None


def test_pipython_sees_a_gcs2_c887(dev):
    assert dev.qIDN().startswith("Physik Instrumente, C-887.52, ")
    assert dev.devname == "C-887.52"
    assert dev.isgcs2
    assert list(dev.axes) == ["X", "Y", "Z", "U", "V", "W"]
    assert float(dev.qCSV()) == 2.0


def test_pipython_startup_references_and_switches_servo_on(dev):
    pitools.startup(dev, refmodes="FRF")
    assert all(dev.qFRF().values())
    assert all(dev.qSVO().values())
    assert dev.IsControllerReady()


def test_pipython_move_waitontarget_and_qpos_equals_target(dev):
    pitools.startup(dev, refmodes="FRF")
    target = {"X": 1.5, "Y": -2e-05, "Z": 3.25, "U": 0.5}
    dev.MOV(target)
    assert any(dev.IsMoving().values())
    pitools.waitontarget(dev, timeout=10)
    pos = dev.qPOS(list(target))
    assert pos == pytest.approx(target, abs=1e-6)
    assert dev.qMOV("X")["X"] == 1.5


def test_pipython_raises_the_controller_error_codes(dev):
    pitools.startup(dev, refmodes="FRF")
    with pytest.raises(GCSError) as e:
        dev.STP()
    assert e.value == 10
    with pytest.raises(GCSError) as e:
        dev.MOV("X", 1000.0)
    assert e.value == 7
    with pytest.raises(GCSError) as e:
        dev.send("FOO")
    assert e.value == 2
    with pytest.raises(GCSError) as e:
        dev.MOV("Q", 1.0)
    assert e.value == 15
    with pytest.raises(GCSError) as e:
        dev.VLS(500.0)
    assert e.value == 8
    dev.StopAll(noraise=True)  # #24, error 10 masked
    assert dev.qERR() == 0


def test_pipython_failed_query_times_out_and_the_next_command_gets_15(dev):
    with pytest.raises(GCSError) as e:
        dev.qPOS("Q")
    assert e.value == -7
    with pytest.raises(GCSError) as e:
        dev.qPOS("X")
    assert e.value == 15
