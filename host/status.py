"""`rpgrip status`: what a board says about itself, to check wiring and firmware."""

from __future__ import annotations

from rpgrip.host.sensor_board import SensorBoard, SensorConfig


def sensor_status(port: str, samples: int = 20) -> list[str]:
    """Handshake, ping and a short stream; lines for a person to read."""
    lines = []
    with SensorBoard(port, config=SensorConfig(rate_hz=100)) as board:
        info = board.info
        assert info is not None
        lines.append(
            f"sensor board on {port}: protocol {info.protocol_version}, firmware "
            f"{info.fw_major}.{info.fw_minor}.{info.fw_patch}, board id {info.board_id:#010x}, "
            f"{info.channel_count} channels, up {info.uptime_ms / 1000:.1f} s"
        )
        lines.append(f"  ping round trip {board.ping() * 1e3:.2f} ms")
        board.start()
        got = [board.read(timeout=1.0) for _ in range(samples)]
        board.stop()
        last = got[-1]
        lines.append("  counts  " + " ".join(f"A{i}={c:4d}" for i, c in enumerate(last.counts)))
        s = board.stats
        lines.append(
            f"  link: {s.frames} frames, {s.bad_frames} bad, {s.seq_gaps} gaps, "
            f"{s.resets} resets; board status {s.board_status}"
        )
    return lines


def print_status(
    sensor_port: str | None, servo_port: str | None, servo_latency_ms: float | None = None
) -> int:
    if not sensor_port and not servo_port:
        print("give --sensor-port and/or --servo-port (rpgrip find-port lists them)")
        return 2
    if sensor_port:
        for line in sensor_status(sensor_port):
            print(line)
    if servo_port:
        from rpgrip.host.dynamixel.status import servo_status

        for line in servo_status(servo_port, latency_ms=servo_latency_ms):
            print(line)
    return 0
