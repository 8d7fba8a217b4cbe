"""The endpoints file: one typed file from the device side (`rpgrip sim`,
`rpgrip emulate`, or written by hand for hardware) to the host, the servo-bus
latency included."""

from __future__ import annotations

import json

import pytest

from rpgrip.host.endpoints import Endpoints, EndpointsError
from rpgrip.host.gripper import Gripper
from rpgrip.host.sensor_model import SensorModel
from rpgrip.sim.devices.sensor_board import HOST_SENSOR_MAX_AGE_MS
from rpgrip.sim.emulate import HOST_BUS_LATENCY_MS, emulated_gripper


def test_round_trip_and_optional_fields(tmp_path):
    full = Endpoints("/dev/ttyUSB0", "/dev/ttyUSB1", "tcp://127.0.0.1:5555", 50.0,
                     sensor_max_age_ms=200.0)  # fmt: skip
    assert Endpoints.load(full.save(tmp_path / "e.json")) == full
    bare = Endpoints("/dev/ttyUSB0", "/dev/ttyUSB1")
    bare.save(tmp_path / "b.json")
    assert json.loads((tmp_path / "b.json").read_text()) == {
        "sensor_port": "/dev/ttyUSB0",
        "servo_port": "/dev/ttyUSB1",
    }
    assert Endpoints.load(tmp_path / "b.json") == bare
    assert bare.arm_endpoint is None and bare.bus_latency_ms is None


@pytest.mark.parametrize(
    ("content", "field"),
    [
        ({"servo_port": "/dev/ttyUSB1"}, "sensor_port"),
        ({"sensor_port": "/dev/ttyUSB0"}, "servo_port"),
        ({"sensor_port": "", "servo_port": "/dev/ttyUSB1"}, "sensor_port"),
        ({"sensor_port": "/dev/ttyUSB0", "servo_port": 7}, "servo_port"),
        ({"sensor_port": "a", "servo_port": "b", "arm_endpoint": ""}, "arm_endpoint"),
        ({"sensor_port": "a", "servo_port": "b", "bus_latency_ms": -1}, "bus_latency_ms"),
        ({"sensor_port": "a", "servo_port": "b", "bus_latency_ms": "50"}, "bus_latency_ms"),
        ({"sensor_port": "a", "servo_port": "b", "bus_latency_ms": True}, "bus_latency_ms"),
        ({"sensor_port": "a", "servo_port": "b", "bus_latency": 50}, "bus_latency"),
        ({"sensor_port": "a", "servo_port": "b", "sensor_max_age_ms": 0}, "sensor_max_age_ms"),
    ],
)
def test_a_bad_field_is_named(tmp_path, content, field):
    path = tmp_path / "e.json"
    path.write_text(json.dumps(content))
    with pytest.raises(EndpointsError, match=field) as info:
        Endpoints.load(path)
    assert info.value.field == field


def test_missing_or_corrupt_file(tmp_path):
    with pytest.raises(EndpointsError, match="no such endpoints file"):
        Endpoints.load(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text('{"sensor_port": ')
    with pytest.raises(EndpointsError, match="not a readable JSON"):
        Endpoints.load(tmp_path / "bad.json")
    (tmp_path / "list.json").write_text("[]")
    with pytest.raises(EndpointsError, match="JSON object"):
        Endpoints.load(tmp_path / "list.json")


def test_gripper_from_endpoints_takes_the_bus_latency_from_the_file(tmp_path):
    with emulated_gripper() as ends:
        assert ends.bus_latency_ms == HOST_BUS_LATENCY_MS
        assert ends.sensor_max_age_ms == HOST_SENSOR_MAX_AGE_MS
        path = ends.save(tmp_path / "e.json")
        with Gripper.from_endpoints(path, sensor_model=SensorModel.nominal()) as g:
            assert g.bus.latency_ms == HOST_BUS_LATENCY_MS
            assert g.max_sample_age == HOST_SENSOR_MAX_AGE_MS / 1000.0
            assert set(g.tendons()) == {0, 1, 2}
        with Gripper.from_endpoints(path, sensor_model=SensorModel.nominal(),
                                    max_sample_age=0.02) as g:  # fmt: skip
            assert g.max_sample_age == 0.02  # the caller's own limit wins
        with pytest.raises(TypeError):  # the file is the one place for it
            Gripper.from_endpoints(ends, bus_latency_ms=1.0)  # type: ignore[misc]
