"""`softarm board emulate | probe | calibrate` (app/cli_board.py) against the emulator."""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

import pytest

from app import cli_board
from core.devices.emulator import BoardEmulator, PtyBoardEmulator
from core.devices.serial_board import SerialBoard
from core.params import load_rig

HARDWARE = Path(__file__).resolve().parent.parent / "rigs" / "hardware.toml"


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="softarm")
    cli_board.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["board", *argv])
    return args.handler(args)


def fast_rig(tmp_path: Path) -> Path:
    """The hardware rig with quick regulators, so a calibration sweep takes a second or two."""
    text = HARDWARE.read_text().replace("time_constant_s = 0.15", "time_constant_s = 0.01")
    text = text.replace("slew_rate_kpa_s = 100.0", "slew_rate_kpa_s = 3000.0")
    path = tmp_path / "hardware.toml"
    path.write_text(text)
    return path


def test_the_hardware_rig_file_loads_as_a_serial_rig():
    rig = load_rig(HARDWARE)
    assert rig.kind == "hardware" and rig.board.kind == "serial" and rig.camera.source == "0"
    assert rig.board.port == "/dev/ttyACM0"


def test_calibrate_recovers_a_miscalibrated_regulators_map(tmp_path):
    rig_path = fast_rig(tmp_path)
    config = cli_board.emulator_config(load_rig(rig_path), miscalibrated=True)
    config.monitor_noise_counts = 0.0
    out = tmp_path / "calibrated.toml"
    with PtyBoardEmulator(BoardEmulator(config)) as emu:
        code = run(["calibrate", "--port", emu.path, "--rig", str(rig_path), "--out", str(out),
                    "--points", "10", "--settle", "0.08"])
    assert code == 0
    board = load_rig(out).board
    for i in range(2):
        assert board.pwm_zero[i] == pytest.approx(config.true_pwm_zero[i], abs=1.0)
        assert board.pwm_per_pa[i] * 1e3 == pytest.approx(config.true_pwm_per_kpa[i], rel=0.02)
    assert load_rig(rig_path).board.pwm_zero == (0.0, 0.0)  # --out leaves the input alone


def test_calibrate_refuses_when_the_regulator_gives_nothing(tmp_path):
    rig_path = fast_rig(tmp_path)
    config = cli_board.emulator_config(load_rig(rig_path))
    config.supply_kpa = 0.0  # no air
    with PtyBoardEmulator(BoardEmulator(config)) as emu, pytest.raises(ValueError, match="usable"):
        run(["calibrate", "--port", emu.path, "--rig", str(rig_path), "--out",
             str(tmp_path / "x.toml"), "--points", "5", "--settle", "0.02"])


def test_probe_prints_the_banner(tmp_path, capsys):
    with PtyBoardEmulator() as emu:
        assert run(["probe", "--port", emu.path, "--rig", str(HARDWARE)]) == 0
    out = capsys.readouterr().out
    assert "softarm-board 1.0.0" in out and "VENTED" in out


def test_probe_without_a_board_fails_cleanly(capsys):
    assert run(["probe", "--port", "/dev/nonexistent-softarm", "--rig", str(HARDWARE)]) == 1
    assert "cannot open" in capsys.readouterr().out


def test_emulate_serves_on_a_pty_until_stopped(tmp_path, capsys):
    link = tmp_path / "ttyBOARD"
    worker = threading.Thread(target=run, args=(["emulate", "--link", str(link),
                                                 "--seconds", "1.5"],))
    worker.start()
    deadline = time.monotonic() + 2
    while not link.exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    board = SerialBoard.open(str(link), load_rig(HARDWARE).board, (30e3, 30e3))
    board.arm()
    board.set_pressures((1e3, 2e3))
    assert board.read().setpoints_pa == (1e3, 2e3)
    board.close()
    worker.join(timeout=5)
    assert str(link) in capsys.readouterr().out
    assert not link.exists()
