"""AT command encoding and PaVE/H.264 on the two real captures."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from fgslam.drivers.ardrone.at import AtEncoder, float_to_int32_bits, int32_bits_to_float, parse_at
from fgslam.drivers.ardrone.pave import (
    H264Decoder,
    H264Encoder,
    PaveDeframer,
    encode_pave,
    iter_pave_frames,
)
from fgslam.errors import PaveError


def test_float_as_int32_bits() -> None:
    assert float_to_int32_bits(-0.8) == -1085485875  # the SDK's example
    assert float_to_int32_bits(0.0) == 0 and float_to_int32_bits(1.0) == 1065353216
    assert int32_bits_to_float(-1085485875) == pytest.approx(-0.8)


def test_at_sequence_increases_and_encodes() -> None:
    e = AtEncoder()
    cmds = [e.pcmd(-0.8, 0, 0, 0), e.takeoff(), e.land(), e.emergency(), e.ftrim(),
            e.config("video:video_channel", "1"), e.config_ids("s", "u", "a"), e.ctrl(), e.comwdg()]
    assert cmds[0] == b"AT*PCMD=1,1,-1085485875,0,0,0\r"
    assert cmds[1] == b"AT*REF=2,290718208\r" and cmds[2] == b"AT*REF=3,290717696\r"
    assert cmds[3] == b"AT*REF=4,290717952\r" and cmds[4] == b"AT*FTRIM=5\r"
    assert cmds[5] == b'AT*CONFIG=6,"video:video_channel","1"\r'
    parsed = parse_at(b"".join(cmds))
    assert [c.sequence for c in parsed] == list(range(1, 10))
    assert parsed[0].to_json()["pcmd"]["roll"] == pytest.approx(-0.8)
    assert parsed[6].args == ("s", "u", "a")
    assert e.pcmd(5.0, 0, 0, 0).split(b",")[2] == str(float_to_int32_bits(1.0)).encode()  # clamped


@pytest.mark.parametrize(("name", "frames", "header"), [("pave.bin", 20, 64), ("pave-68.bin", 5, 68)])
def test_pave_real_captures(datasets_dir: Path, name: str, frames: int, header: int) -> None:
    data = (datasets_dir / "ardrone_navdata_packets" / name).read_bytes()
    got = list(iter_pave_frames(data))
    assert len(got) == frames and all(f.header_size == header for f in got)
    assert all((f.display_width, f.display_height, f.encoded_height) == (640, 360, 368) for f in got)
    dec = H264Decoder()
    pics = [p for f in got for p in dec.decode(f.payload)]
    first_idr = next(i for i, f in enumerate(got) if f.frame_type == 1)
    assert len(pics) == frames - first_idr and pics[0].shape == (360, 640, 3)
    # the driver's default: the luma plane, the gray the BGR picture converts to (within the YUV rounding)
    gray_dec = H264Decoder(color=False)
    grays = [p for f in got for p in gray_dec.decode(f.payload)]
    assert len(grays) == len(pics) and grays[0].shape == (360, 640) and grays[0].dtype == np.uint8
    assert np.abs(grays[-1].astype(int) - cv2.cvtColor(pics[-1], cv2.COLOR_BGR2GRAY).astype(int)).mean() < 3.0
    df = PaveDeframer()
    chunked = [f for i in range(0, len(data), 1000) for f in df.feed(b"junk" * (i == 0) + data[i:i + 1000])]
    assert [f.frame_number for f in chunked] == [f.frame_number for f in got]


def test_pave_truncated_raises(datasets_dir: Path) -> None:
    data = (datasets_dir / "ardrone_navdata_packets" / "pave-68.bin").read_bytes()
    with pytest.raises(PaveError):
        list(iter_pave_frames(data[:-10]))
    with pytest.raises(PaveError):
        list(iter_pave_frames(b"XXXX" + data))


def test_encode_pave_round_trip() -> None:
    enc = H264Encoder(640, 360, 30)
    rng = np.random.default_rng(0)
    img = (rng.random((360, 640)) * 255).astype(np.uint8)
    stream = b"".join(encode_pave(p, i, 1000 + 33 * i, 1 if k else 3, header_size=68)
                      for i in range(3) for p, k in enc.encode(img))
    frames = list(iter_pave_frames(stream))
    assert len(frames) == 3 and frames[0].frame_type == 1 and frames[2].timestamp_ms == 1066
    dec = H264Decoder()
    assert dec.decode(frames[0].payload)[0].shape == (360, 640, 3)
    back = H264Decoder(color=False).decode(frames[0].payload)[0]  # a gray image in, its luma out
    assert back.shape == (360, 640) and np.abs(back.astype(int) - img.astype(int)).mean() < 40


def test_cli_inspect_pave(datasets_dir: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from fgslam.cli import app

    r = CliRunner().invoke(app, ["inspect", "pave", str(datasets_dir / "ardrone_navdata_packets" / "pave-68.bin"),
                                 "--frames-out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    j = json.loads(r.output)
    assert j["frames"] == 5 and j["decoded"] == 5 and len(list(tmp_path.glob("*.png"))) == 5
