"""`--log tensorboard`: every metric row of metrics.jsonl also as TensorBoard scalars."""

import json
import struct

import pytest

from artjax import cli
from artjax import config as C
from artjax.run import launch, loggers
from tests.artjax.helpers import tiny_config

pytestmark = pytest.mark.timeout(300)


def _scalars(folder):
    """{(tag, step): value} of the TensorBoard event files in `folder` (TFRecord framing:
    length, its CRC, the Event proto, its CRC)."""
    from tensorboardX.proto import event_pb2

    out = {}
    for path in folder.glob("events.out.tfevents.*"):
        data = path.read_bytes()
        at = 0
        while at < len(data):
            (length,) = struct.unpack("<Q", data[at:at + 8])
            event = event_pb2.Event.FromString(data[at + 12:at + 12 + length])
            at += 12 + length + 4
            for v in event.summary.value:
                out[v.tag, event.step] = v.simple_value
    return out


def test_tensorboard_gets_every_metric_row(tmp_path):
    pytest.importorskip("tensorboardX")
    out = tmp_path / "run"
    with loggers.logging_to(loggers.parse("tensorboard")):
        launch.train(tiny_config(out), progress=False, log=lambda *a: None)
    scalars = _scalars(out / "tensorboard")
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 16
    for row in rows:
        for name in ("return_mean", "total_loss", "entropy", "env_steps"):
            if row[name] is not None:
                got = scalars[f"{name}/seed_{row['seed']}", row["update"]]
                assert got == pytest.approx(row[name], rel=1e-6)


def test_unknown_sinks_are_refused_before_anything_compiles():
    with pytest.raises(C.ConfigError, match="--log: unknown sink 'mlflow'; known: tensorboard"):
        loggers.parse("tensorboard,mlflow")
    with pytest.raises(SystemExit, match="--log: unknown sink 'mlflow'"):
        cli.main(["train", "--log", "mlflow"])
    assert loggers.parse("") == ()


def test_wandb_gets_every_metric_row_offline(tmp_path, monkeypatch):
    """The W&B calls (a fake module records them), then the real package's offline run."""
    import sys
    import types

    calls = []

    class Run:
        def log(self, values, step):
            calls.append(("log", step, dict(values)))

        def finish(self):
            calls.append(("finish",))

    fake = types.SimpleNamespace(init=lambda **kw: calls.append(("init", kw)) or Run(),
                                 Settings=lambda **kw: kw)
    monkeypatch.setitem(sys.modules, "wandb", fake)
    rows = [{"seed": s, "update": u, "return_mean": u + s / 10, "total_loss": None}
            for u in (1, 2) for s in (0, 1)]
    (tmp_path / "config.json").write_text('{"env": "navigation"}')
    with loggers.logging_to(("wandb",)):
        loggers.write(tmp_path, rows)
    assert calls[0][0] == "init" and calls[0][1]["mode"] == "offline"
    assert calls[0][1]["dir"] == str(tmp_path) and calls[0][1]["config"] == {"env": "navigation"}
    assert calls[1:] == [("log", 1, {"return_mean/seed_0": 1.0, "return_mean/seed_1": 1.1}),
                         ("log", 2, {"return_mean/seed_0": 2.0, "return_mean/seed_1": 2.1}),
                         ("finish",)]
    monkeypatch.undo()

    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    with loggers.logging_to(loggers.parse("wandb")):
        loggers.write(tmp_path, rows)
    run_files = list((tmp_path / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(run_files) == 1 and run_files[0].stat().st_size > 0
