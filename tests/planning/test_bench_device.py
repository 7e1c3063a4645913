"""bench/tabular.py and bench/control.py take --device: cuda runs rlblocks on the GPU, and without one both stop with
an error that names the fix (checked here on the CPU); --device cpu runs as before."""

import importlib.util
import pathlib

import pytest
import torch

BENCH = pathlib.Path(__file__).resolve().parents[2] / "bench"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module", params=["tabular", "control"])
def bench(request):
    return _load(request.param)


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present: --device cuda would run the bench")
def test_cuda_without_a_gpu_exits_naming_the_fix(bench, capsys):
    with pytest.raises(SystemExit) as err:
        bench.main(["--device", "cuda", "--quick"])
    assert err.value.code == 2  # argparse's usage error, before any work
    msg = capsys.readouterr().err
    assert "--device cuda: no CUDA device here" in msg and "run with --device cpu" in msg


@pytest.mark.parametrize(("name", "words"), [("tpu", "is not a torch device"), ("meta", "cpu or cuda only")])
def test_unknown_devices_exit_with_the_choices(bench, capsys, name, words):
    with pytest.raises(SystemExit):
        bench.main(["--device", name, "--quick"])
    assert words in capsys.readouterr().err


def test_lqr_bench_runs_on_the_cpu_device(tmp_path):
    control = _load("control")
    out = tmp_path / "lqr.md"
    report = control.main(["--device", "cpu", "--problems", "lqr", "--quick", "--batch", "8", "--repeats", "1",
                           "--out", str(out)])
    assert out.read_text() == report + "\n"
    rows = [line for line in report.splitlines() if "| rlblocks lqr" in line]
    assert len(rows) == 2 and "native doubling kernel, cpu" in rows[0] and "batched torch, cpu" in rows[1]
    for row in rows:
        assert float(row.split("|")[7]) <= 1e-8  # max abs K - K_scipy
    assert "everything on the CPU" in report and "Pendulum" not in report
