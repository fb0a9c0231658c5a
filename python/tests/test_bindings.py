"""Tests of the eca_grasp Python bindings against the `quantize` CLI.

Run by .ci/python.sh (pytest). Needs the module installed (`maturin develop`) and the
`quantize` binary: $QUANTIZE_BIN, else target/release/quantize under $ECA_GRASP_ROOT (the
repository root, default: two folders up from this file).
"""

import json
import os
import re
import subprocess
import threading
import zlib
from pathlib import Path

import numpy as np
import pytest
import tifffile
from PIL import Image

import eca_grasp

ROOT = Path(os.environ.get("ECA_GRASP_ROOT", Path(__file__).resolve().parents[2]))
QUANTIZE = os.environ.get("QUANTIZE_BIN", str(ROOT / "target" / "release" / "quantize"))
WEIGHTS = ROOT / "models" / "eca-graspnet-c16.safetensors"
SIZE = 112


def cli(*args, ok=True):
    """Runs the quantize binary; returns the completed process (checked when `ok`)."""
    p = subprocess.run([QUANTIZE, *map(str, args)], capture_output=True, text=True)
    if ok:
        assert p.returncode == 0, f"quantize {args} failed: {p.stderr}"
    else:
        assert p.returncode != 0, f"quantize {args} succeeded: {p.stdout}"
    return p


def cli_error(*args):
    """The one-line error the CLI prints for `args`, without its `error: ` prefix."""
    line = cli(*args, ok=False).stderr.strip()
    assert line.startswith("error: "), line
    assert "\n" not in line, line
    return line[len("error: "):]


def raises_error(fn, *args, **kwargs):
    """Calls fn, which must raise eca_grasp.Error (never a PanicException); its message."""
    try:
        fn(*args, **kwargs)
    except BaseException as e:  # noqa: B036 - a PanicException is a BaseException
        assert type(e).__name__ != "PanicException", f"panic across the FFI boundary: {e!r}"
        assert isinstance(e, eca_grasp.Error), f"expected eca_grasp.Error, got {e!r}"
        assert isinstance(e, ValueError)
        msg = str(e)
        assert msg and "\n" not in msg, repr(msg)
        return msg
    pytest.fail(f"{fn.__name__}{args} raised nothing")


@pytest.fixture(scope="session")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("eca-grasp-py")


@pytest.fixture(scope="session")
def blob():
    return eca_grasp.quantize(str(WEIGHTS), calib_synthetic=2, size=SIZE)


@pytest.fixture(scope="session")
def blob_file(work, blob):
    path = work / "model.egq"
    path.write_bytes(blob)
    return path


@pytest.fixture(scope="session")
def scenes(work):
    out = work / "synth"
    cli("synth", "--out", out, "--count", 2)
    return out


def load_scene(scenes, i=0):
    rgb = np.asarray(Image.open(scenes / f"pcd{i:04d}r.png").convert("RGB"))
    depth = tifffile.imread(scenes / f"pcd{i:04d}d.tiff")
    assert rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3
    assert depth.dtype == np.float32 and depth.shape == rgb.shape[:2]
    return rgb, depth


def detect(blob_file, rgb_path, depth_path, work, name="detect.json"):
    """`quantize detect`'s maps-crc32 line (as an int) and its --json result."""
    js = work / name
    if js.exists():
        js.unlink()
    p = cli("detect", "--blob", blob_file, "--rgb", rgb_path, "--depth", depth_path,
            "--grasps", 5, "--json", js)
    m = re.search(r"^maps-crc32: ([0-9a-f]{8})$", p.stdout, re.M)
    assert m, p.stdout
    return int(m.group(1), 16), json.loads(js.read_text())


# --- round trips against the CLI ---------------------------------------------------------

def test_quantize_gives_the_cli_blob(work, blob):
    assert isinstance(blob, bytes) and len(blob) > 1000
    out = work / "cli.egq"
    # The bindings' default precision is int8 (their Model runs int8 blobs); the CLI's, auto.
    cli("--weights", WEIGHTS, "--calib-synthetic", 2, "--size", SIZE, "--precision", "int8",
        "--out", out)
    assert out.read_bytes() == blob
    default = work / "cli-default.egq"
    cli("--weights", WEIGHTS, "--calib-synthetic", 2, "--size", SIZE, "--out", default)
    assert default.read_bytes() == eca_grasp.quantize(str(WEIGHTS), calib_synthetic=2, size=SIZE,
                                                      precision="auto")


def test_quantize_takes_the_precision_options_of_the_cli(work):
    # One setting of the README (GPTQ codes, auto within twice the int8 streamed arena), and
    # a budget in bytes: the CLI's bytes, with the options spelt as on its command line.
    opts = dict(precision="auto", arena_schedule="streamed", arena_budget="2x",
                weight_rounding="gptq")
    got = eca_grasp.quantize(str(WEIGHTS), calib_synthetic=2, size=SIZE, **opts)
    out = work / "cli-auto.egq"
    cli("--weights", WEIGHTS, "--calib-synthetic", 2, "--size", SIZE, "--precision", "auto",
        "--arena-schedule", "streamed", "--arena-budget", "2x", "--weight-rounding", "gptq",
        "--out", out)
    assert out.read_bytes() == got
    assert got != eca_grasp.quantize(str(WEIGHTS), calib_synthetic=2, size=SIZE)
    int16 = eca_grasp.quantize(str(WEIGHTS), calib_synthetic=2, size=SIZE, precision="int16",
                               weight_rounding="gptq-sequential")
    out = work / "cli-int16.egq"
    cli("--weights", WEIGHTS, "--calib-synthetic", 2, "--size", SIZE, "--precision", "int16",
        "--weight-rounding", "gptq-sequential", "--out", out)
    assert out.read_bytes() == int16
    big = eca_grasp.quantize(str(WEIGHTS), calib_synthetic=2, size=SIZE, precision="auto",
                             arena_budget=10**9)
    out = work / "cli-big.egq"
    cli("--weights", WEIGHTS, "--calib-synthetic", 2, "--size", SIZE, "--precision", "auto",
        "--arena-budget", 10**9, "--out", out)
    assert out.read_bytes() == big
    for bad in (dict(precision="int4"), dict(weight_rounding="best"),
                dict(precision="auto", arena_budget="0.5x"),
                dict(precision="auto", arena_budget=1.5),
                dict(precision="auto", arena_schedule="rows"),
                dict(arena_budget="2x")):
        raises_error(eca_grasp.quantize, str(WEIGHTS), calib_synthetic=2, size=SIZE, **bad)


def test_run_gives_the_maps_crc32_of_detect(work, blob, blob_file, scenes):
    rgb, depth = load_scene(scenes)
    model = eca_grasp.Model(blob)
    assert (model.arch, model.in_channels, model.size) == ("eca-graspnet", 4, SIZE)
    out = model.run(rgb, depth)
    assert set(out) == {"pos", "cos", "sin", "width", "maps_crc32", "crop"}
    for k in ("pos", "cos", "sin", "width"):
        assert out[k].dtype == np.int8 and out[k].shape == (SIZE, SIZE), k
    # maps_crc32 is CRC-32 (zlib's) over the four maps, planar, in that order.
    planar = b"".join(out[k].tobytes() for k in ("pos", "cos", "sin", "width"))
    assert zlib.crc32(planar) == out["maps_crc32"]
    crc, js = detect(blob_file, scenes / "pcd0000r.png", scenes / "pcd0000d.tiff", work)
    assert out["maps_crc32"] == crc
    assert list(out["crop"]) == js["crop"]
    assert model.grasps(5) == js["grasps"]
    assert model.grasps(1) == js["grasps"][:1]


def test_nan_depth_is_missing_as_in_detect(work, blob, blob_file, scenes):
    rgb, depth = load_scene(scenes, 1)
    depth = depth.copy()
    depth[::7, ::3] = np.nan
    depth[40:60, 100:200] = np.inf
    path = work / "nan_d.tiff"
    tifffile.imwrite(path, depth)
    assert np.array_equal(tifffile.imread(path), depth, equal_nan=True)
    out = eca_grasp.Model(blob).run(rgb, depth)
    crc, _ = detect(blob_file, scenes / "pcd0001r.png", path, work, "nan.json")
    assert out["maps_crc32"] == crc


def test_schedules_and_from_file_agree(blob, blob_file, scenes):
    rgb, depth = load_scene(scenes)
    a = eca_grasp.Model(blob).run(rgb, depth)["maps_crc32"]
    streamed = eca_grasp.Model.from_file(str(blob_file), schedule="streamed")
    assert streamed.schedule == "streamed"
    assert streamed.run(rgb, depth)["maps_crc32"] == a


def test_runs_in_threads_give_the_same_maps(blob, scenes):
    rgb, depth = load_scene(scenes)
    model = eca_grasp.Model(blob)
    want = model.run(rgb, depth)["maps_crc32"]
    got = []
    threads = [threading.Thread(target=lambda: got.append(model.run(rgb, depth)["maps_crc32"]))
               for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert got == [want] * 3


def test_evaluate_gives_the_eval_json(work, blob, blob_file, scenes):
    js = work / "eval.json"
    cli("eval", "--weights", WEIGHTS, "--blob", blob_file, "--data", scenes, "--json", js)
    want = json.loads(js.read_text())
    got = eca_grasp.evaluate(str(WEIGHTS), blob, str(scenes))
    assert isinstance(got, dict)
    assert len(got["images"]) == 2 and "int8" in got
    assert got == want
    assert eca_grasp.evaluate(str(WEIGHTS), str(blob_file), str(scenes)) == want


# --- errors ------------------------------------------------------------------------------

def test_corrupt_blob_is_an_error_with_the_cli_message(work, blob, scenes):
    bad = bytearray(blob)
    bad[len(bad) // 2] ^= 0x40
    msg = raises_error(eca_grasp.Model, bytes(bad))
    assert "is not a usable model blob" in msg
    path = work / "corrupt.egq"
    path.write_bytes(bytes(bad))
    from_file = raises_error(eca_grasp.Model.from_file, str(path))
    assert from_file == cli_error("detect", "--blob", path, "--rgb", scenes / "pcd0000r.png",
                                  "--depth", scenes / "pcd0000d.tiff")
    # The same cause after the file name as after "the blob (N bytes)".
    assert msg.split(" is not a usable model blob")[1] == \
        from_file.split(" is not a usable model blob")[1]


@pytest.mark.parametrize("cut", [0, 1, 16, 100, -4, -1])
def test_truncated_blob_is_an_error(blob, cut):
    raises_error(eca_grasp.Model, blob[:cut])


def test_bad_arrays_are_errors(blob, scenes):
    rgb, depth = load_scene(scenes)
    model = eca_grasp.Model(blob)
    cases = [
        (rgb[:, :, :2].copy(), depth, "rgb must be a uint8 array of shape (H, W, 3)"),
        (rgb[:, :, 0].copy(), depth, "rgb must be a uint8 array"),
        (np.dstack([rgb, rgb[:, :, :1]]), depth, "rgb must be"),
        (rgb.astype(np.float32), depth, "got a float32 array"),
        (rgb, depth.astype(np.float64), "depth must be a float32 array"),
        (rgb, depth[None], "depth must be a float32 array of shape (H, W)"),
        (rgb.tolist(), depth, "rgb must be a numpy array"),
        (rgb[:, ::-1], depth, "not C-contiguous"),
        (rgb, np.asfortranarray(depth), "not C-contiguous"),
        (rgb[:0], depth[:0], "empty"),
        (rgb[:200].copy(), depth, "RGB is"),  # size mismatch
        (rgb[:50, :50].copy(), depth[:50, :50].copy(), "does not fit"),
        (None, depth, "needs the RGB image"),
        (rgb, None, "needs the depth image"),
    ]
    for r, d, want in cases:
        msg = raises_error(model.run, r, d)
        assert want in msg, (want, msg)


def test_all_nan_depth_is_an_error(blob, scenes):
    rgb, depth = load_scene(scenes)
    msg = raises_error(eca_grasp.Model(blob).run, rgb, np.full_like(depth, np.nan))
    assert "no finite depth value in the crop" in msg
    # Readings outside the centre crop only: still none in it.
    d = np.full_like(depth, np.nan)
    d[:5, :5] = 0.7
    raises_error(eca_grasp.Model(blob).run, rgb, d)


def test_grasps_errors(blob, scenes):
    model = eca_grasp.Model(blob)
    assert "run() first" in raises_error(model.grasps, 3)
    model.run(*load_scene(scenes))
    assert "--grasps must be in 1..=8, got 0" == raises_error(model.grasps, 0)
    raises_error(model.grasps, 9)
    assert len(model.grasps(8)) <= 8


def test_quantize_errors_carry_the_cli_message(work):
    missing = work / "absent.safetensors"
    msg = raises_error(eca_grasp.quantize, str(missing), calib_synthetic=2, size=SIZE)
    assert msg == cli_error("--weights", missing, "--calib-synthetic", 2, "--size", SIZE,
                            "--out", work / "x.egq")
    assert raises_error(eca_grasp.quantize, str(WEIGHTS), calib_synthetic=2, size=30) == \
        cli_error("--weights", WEIGHTS, "--calib-synthetic", 2, "--size", 30,
                  "--out", work / "x.egq")
    raises_error(eca_grasp.quantize, str(WEIGHTS))  # no calibration
    raises_error(eca_grasp.quantize, str(WEIGHTS), str(work), calib_synthetic=2)
    assert "--method" in raises_error(eca_grasp.quantize, str(WEIGHTS), calib_synthetic=2,
                                      method="best")
    raises_error(eca_grasp.quantize, str(WEIGHTS), str(work / "no-such-dir"), size=SIZE)


def test_evaluate_errors(work, blob):
    raises_error(eca_grasp.evaluate, str(WEIGHTS), blob, str(work / "no-such-dir"))
    raises_error(eca_grasp.evaluate, str(WEIGHTS), blob[:100], str(work))
    raises_error(eca_grasp.evaluate, str(WEIGHTS), blob, str(work), format="coco")
