"""SensorBoard against the Python board emulator, over a real pty."""

from __future__ import annotations

import itertools
import time

import pytest

from rpgrip.host.errors import CommandRejected, CommTimeout, DeviceNotConnected, VersionMismatch
from rpgrip.host.sensor_board import SensorBoard, SensorConfig
from rpgrip.host.spec import counts_from_millivolts
from rpgrip.sim.devices.sensor_board import SensorBoardEmulator, SensorFaults

LEVELS = [300.0, 900.0, 1500.0, 2100.0, 2700.0, 3300.0, 3900.0, 4500.0]
EXPECTED = [counts_from_millivolts(v) for v in LEVELS]


@pytest.fixture
def emulator():
    with SensorBoardEmulator() as emu:
        emu.set_voltages(LEVELS)
        yield emu


def wait_settled(board: SensorBoard, expected: list[int], timeout: float = 2.0):
    """Read until every channel is within one count of `expected`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sample = board.read(timeout=1.0)
        if all(abs(c - e) <= 1 for c, e in zip(sample.counts, expected, strict=True)):
            return sample
    raise AssertionError(f"readings never settled to {expected}, last {sample.counts}")


def test_handshake_reports_board(emulator):
    with SensorBoard(emulator.port) as board:
        assert board.info is not None
        assert board.info.protocol_version == 1
        assert board.info.channel_count == 8
        assert board.info.board_id == emulator.board_id
        assert board.ping() < 0.5


def test_stream_reads_injected_voltages(emulator):
    config = SensorConfig(rate_hz=500, cutoff_hz=50)
    with SensorBoard(emulator.port, config=config) as board:
        board.start()
        sample = wait_settled(board, EXPECTED)
        assert sample.channel_mask == 0xFF
        emulator.set_voltages(list(reversed(LEVELS)))
        wait_settled(board, list(reversed(EXPECTED)))
        assert board.stats.bad_frames == 0
        assert board.stats.seq_gaps == 0


def test_read_never_returns_a_sample_twice(emulator):
    with SensorBoard(emulator.port, config=SensorConfig(rate_hz=200)) as board:
        board.start()
        got = [board.read() for _ in range(50)]
        stamps = [s.t_us for s in got]
        assert stamps == sorted(set(stamps))
        # Drift-free 200 Hz: every stamp on the 5 ms tick grid. A tick the Python
        # emulator could not serve in time is skipped and counted, never shifted.
        assert all((b - a) % 5000 == 0 for a, b in itertools.pairwise(stamps))


def test_no_stale_data_after_stop(emulator):
    with SensorBoard(emulator.port, config=SensorConfig(rate_hz=200)) as board:
        board.start()
        board.read()
        board.stop()
        board.drain()
        with pytest.raises(CommandRejected):
            board.read(timeout=0.2)
        time.sleep(0.15)
        with pytest.raises(CommTimeout):
            board.latest(max_age=0.1)


def test_silent_board_times_out(emulator):
    with SensorBoard(emulator.port, config=SensorConfig(rate_hz=200)) as board:
        board.start()
        board.read()
        emulator.faults.silent = True
        time.sleep(0.05)
        board.drain()
        with pytest.raises(CommTimeout):
            board.read(timeout=0.3)
        with pytest.raises(CommTimeout):
            board.latest(max_age=0.05)


def test_silent_board_fails_connect():
    with SensorBoardEmulator(faults=SensorFaults(silent=True)) as emu:
        board = SensorBoard(emu.port, hello_timeout=0.5, command_timeout=0.1)
        with pytest.raises(CommTimeout, match="no HELLO or INFO"):
            board.connect()
        assert not board.connected


def test_corrupted_bytes_are_dropped_never_delivered(emulator):
    with SensorBoard(emulator.port, config=SensorConfig(rate_hz=500, cutoff_hz=50)) as board:
        board.start()
        wait_settled(board, EXPECTED)
        emulator.faults.corrupt_bytes = 0.002
        time.sleep(1.0)
        emulator.faults.corrupt_bytes = 0.0
        delivered = board.drain()
        assert board.stats.bad_frames > 0
        assert board.stats.seq_gaps > 0
        assert delivered
        for sample in delivered:
            assert all(abs(c - e) <= 1 for c, e in zip(sample.counts, EXPECTED, strict=True))


def test_board_reset_is_seen_and_stream_restored(emulator):
    with SensorBoard(emulator.port, config=SensorConfig(rate_hz=200)) as board:
        board.start()
        before = board.read()
        emulator.reset()
        deadline = time.monotonic() + 2.0
        while board.stats.resets == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert board.stats.resets == 1
        after = board.read(timeout=2.0)
        assert after.epoch == before.epoch + 1
        assert board.config.rate_hz == 200


def test_watchdog_reset_command(emulator):
    with SensorBoard(emulator.port) as board:
        hello = board.reset()
        assert hello.reset_cause & 0x08
        assert board.stats.resets == 1


def test_disconnect_raises_device_not_connected():
    emu = SensorBoardEmulator()
    emu.start()
    board = SensorBoard(emu.port, config=SensorConfig(rate_hz=200)).connect()
    try:
        board.start()
        board.read()
        emu.stop()
        with pytest.raises(DeviceNotConnected):
            for _ in range(400):
                board.read(timeout=0.5)
    finally:
        board.close()


def test_version_mismatch_is_typed():
    with (
        SensorBoardEmulator(protocol_version=2) as emu,
        pytest.raises(VersionMismatch, match="protocol 2"),
    ):
        SensorBoard(emu.port).connect()


def test_bad_config_is_refused_before_sending(emulator):
    with SensorBoard(emulator.port) as board:
        with pytest.raises(ValueError):
            board.configure(SensorConfig(rate_hz=2000))
        with pytest.raises(ValueError):
            board.configure(SensorConfig(rate_hz=100, cutoff_hz=50))
        assert board.config.rate_hz == 100


def test_open_missing_port_is_typed():
    with pytest.raises(DeviceNotConnected, match="cannot open"):
        SensorBoard("/dev/does-not-exist").connect()


def test_emulator_nacks_unknown_and_malformed_commands(emulator):
    import serial

    from rpgrip.protocol import Decoder, Nack, NackReason, Status, encode_raw

    with serial.Serial(emulator.port, timeout=0.05) as port:
        port.write(encode_raw(0x7E, 5))  # unknown type, seq 5
        port.write(encode_raw(0x13, 6, b"\x01"))  # PING with 1 byte instead of 4
        decoder, got = Decoder(), []
        deadline = time.monotonic() + 2.0

        def counted_both() -> bool:
            return any(isinstance(f.msg, Status) and f.msg.bad_commands == 2 for f in got)

        while time.monotonic() < deadline and not counted_both():
            got += decoder.feed(port.read(256))
    nacks = [f.msg for f in got if isinstance(f.msg, Nack)]
    assert (nacks[0].cmd_type, nacks[0].cmd_seq, nacks[0].reason) == (
        0x7E,
        5,
        NackReason.UNKNOWN_TYPE,
    )
    assert (nacks[1].cmd_seq, nacks[1].reason) == (6, NackReason.BAD_LENGTH)
    status = [f.msg for f in got if isinstance(f.msg, Status)][-1]
    assert status.bad_commands == 2
    assert status.bad_frames == 0


def test_unplug_and_replug_recovers_with_reconnect(emulator):
    board = SensorBoard(emulator.port, config=SensorConfig(rate_hz=200)).connect()
    try:
        board.start()
        before = board.read()
        emulator.disconnect()
        with pytest.raises(DeviceNotConnected):
            for _ in range(400):
                board.read(timeout=0.5)
        with pytest.raises(DeviceNotConnected):
            board.latest()
        emulator.reconnect()
        board.reconnect()
        after = board.read(timeout=2.0)
        assert after.epoch > before.epoch
        assert board.streaming
    finally:
        board.close()
