"""`softarm board emulate | probe | calibrate` (app/cli/board.py) against the emulator."""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

import pytest

from app.cli import board as cli_board
from core.devices.base import BoardFault
from core.devices.emulator import BoardEmulator, EmulatorConfig, PtyBoardEmulator
from core.devices.serial_board import SerialBoard
from core.params import BoardParams, load_rig

RIGS = Path(__file__).resolve().parents[2] / "rigs"
HARDWARE = RIGS / "hardware.toml"


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="softarm")
    cli_board.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["board", *argv])
    return args.handler(args)


def fast_rig(tmp_path: Path, source: Path = HARDWARE) -> Path:
    """A rig with quick regulators, so a calibration sweep takes a second or two."""
    text = source.read_text()
    assert "time_constant_s = 0.15" in text and "slew_rate_kpa_s = 100.0" in text
    text = text.replace("time_constant_s = 0.15", "time_constant_s = 0.01")
    text = text.replace("slew_rate_kpa_s = 100.0", "slew_rate_kpa_s = 3000.0")
    path = tmp_path / source.name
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
    assert "softarm-board 3.0.0 (protocol 3, 2 channels)" in out and "VENTED" in out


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


def serve_emulate(tmp_path: Path, argv: list[str]) -> tuple[threading.Thread, Path]:
    link = tmp_path / "ttyBOARD"
    worker = threading.Thread(target=run, args=(["emulate", "--link", str(link), *argv],))
    worker.start()
    deadline = time.monotonic() + 2
    while not link.exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    return worker, link


def test_emulate_serves_a_board_of_the_asked_channel_count(tmp_path, capsys):
    worker, link = serve_emulate(tmp_path, ["--channels", "4", "--seconds", "1.5"])
    rig = load_rig(RIGS / "sim_2section.toml")  # four muscles
    board = SerialBoard.open(str(link), rig.board, (30e3,) * 4)
    assert board.banner.channels == 4
    board.arm()
    board.set_pressures((1e3, 2e3, 3e3, 4e3))
    assert board.read().setpoints_pa == (1e3, 2e3, 3e3, 4e3)
    board.close()
    with pytest.raises(BoardFault, match="has 4 channels but the rig has 2 muscles"):
        SerialBoard.open(str(link), load_rig(HARDWARE).board, (30e3, 30e3))
    worker.join(timeout=5)
    assert "4 channels" in capsys.readouterr().out


def test_emulate_takes_the_rigs_muscle_count_by_default(tmp_path):
    worker, link = serve_emulate(tmp_path, ["--rig", str(RIGS / "sim_2section.toml"),
                                            "--seconds", "1.0"])
    board = SerialBoard.open(str(link), BoardParams(kind="serial"), (30e3,) * 4)
    assert board.banner.channels == 4
    board.close()
    worker.join(timeout=5)


@pytest.mark.parametrize("bad", ["0", "9"])
def test_emulate_refuses_a_channel_count_the_protocol_has_not(bad):
    with pytest.raises(ValueError, match="--channels"):
        run(["emulate", "--channels", bad, "--seconds", "0"])


def test_probe_refuses_a_board_with_another_channel_count(capsys):
    with PtyBoardEmulator(BoardEmulator(EmulatorConfig(n_channels=4))) as emu:
        assert run(["probe", "--port", emu.path, "--rig", str(HARDWARE)]) == 1
    assert "has 4 channels but the rig has 2 muscles" in capsys.readouterr().out


def four_channel_rig(tmp_path: Path) -> Path:
    return fast_rig(tmp_path, RIGS / "sim_2section.toml")


def test_calibrate_each_of_four_channels(tmp_path, capsys):
    rig_path = four_channel_rig(tmp_path)
    config = cli_board.emulator_config(load_rig(rig_path), miscalibrated=True)
    config.monitor_noise_counts = 0.0
    assert config.n_channels == 4
    out = tmp_path / "calibrated.toml"
    with PtyBoardEmulator(BoardEmulator(config)) as emu:
        code = run(["calibrate", "--port", emu.path, "--rig", str(rig_path), "--out", str(out),
                    "--points", "8", "--settle", "0.06"])
    assert code == 0
    board = load_rig(out).board
    assert len(board.pwm_zero) == len(board.pwm_per_pa) == 4
    for i in range(4):
        assert board.pwm_zero[i] == pytest.approx(config.true_pwm_zero[i], abs=1.0)
        assert board.pwm_per_pa[i] * 1e3 == pytest.approx(config.true_pwm_per_kpa[i], rel=0.02)
    assert "channel 4 (tip_minus)" in capsys.readouterr().out


def test_calibrate_one_channel_keeps_the_others(tmp_path):
    rig_path = four_channel_rig(tmp_path)
    config = cli_board.emulator_config(load_rig(rig_path), miscalibrated=True)
    config.monitor_noise_counts = 0.0
    out = tmp_path / "calibrated.toml"
    with PtyBoardEmulator(BoardEmulator(config)) as emu:
        assert run(["calibrate", "--port", emu.path, "--rig", str(rig_path), "--out", str(out),
                    "--points", "8", "--settle", "0.06", "--channel", "3"]) == 0
    before, after = load_rig(rig_path).board, load_rig(out).board
    assert after.pwm_zero[2] == pytest.approx(config.true_pwm_zero[2], abs=1.0)
    for i in (0, 1, 3):
        assert (after.pwm_zero[i], after.pwm_per_pa[i]) == pytest.approx(
            (before.pwm_zero[i], before.pwm_per_pa[i]))


@pytest.mark.parametrize("bad", ["0", "5"])
def test_calibrate_refuses_a_channel_the_rig_has_not(tmp_path, bad):
    with pytest.raises(ValueError, match="--channel must lie in 1..4"):
        run(["calibrate", "--port", "/dev/nonexistent-softarm", "--rig",
             str(four_channel_rig(tmp_path)), "--channel", bad])
