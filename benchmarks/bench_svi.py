"""SVI steps per second at batch 1024 (paper sizes: hidden 20, 100), side by side for the
ELBOs and decoders; the default model with 1 and 2 intra-op threads on an idle machine and
beside one busy process; and time to convergence on the paper-scale dataset.

Run: .venv/bin/python benchmarks/bench_svi.py [--data runs/paper] [--no-convergence]
(the paper-scale data are simulated into --data first when absent, not timed).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from guides import GuideSpec, build_guide
from models import ModelSpec, build_model
from rfe_pyro.data.io import load_table
from rfe_pyro.data.tensors import TireData
from rfe_pyro.inference.batches import joint_parameters, label_rows
from rfe_pyro.inference.losses import make_elbo
from rfe_pyro.inference.svi import fit
from rfe_pyro.inference.train_config import TrainConfig
from rfe_pyro.nets import Normalizer
from rfe_pyro.physics.tir import default_tire_path, read_tir
from rfe_pyro.simulation.dataset import SimConfig, simulate_dataset, write_dataset


def steps_per_second(data: TireData, decoder: str, elbo_name: str, n: int = 300) -> float:
    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = build_model(ModelSpec(decoder=decoder), norm, read_tir(default_tire_path()))
    guide = build_guide(GuideSpec(), norm, model.prior, model.label_sigma)
    opt = torch.optim.Adam(joint_parameters(model, guide), lr=1e-3)
    elbo = make_elbo(elbo_name)
    labels = label_rows(data.mu, 0.5, 0)
    g = torch.Generator().manual_seed(0)
    times = []
    for i in range(n + 20):
        idx = torch.randint(len(data), (1024,), generator=g)
        t0 = time.perf_counter()
        loss = elbo.differentiable_loss(model, guide, data.inputs[idx], data.obs[idx],
                                        mu_label=labels[idx], index=idx, num_data=len(data))
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i >= 20:  # warm-up excluded
            times.append(time.perf_counter() - t0)
    times.sort()
    return 1.0 / times[len(times) // 2]


def _burn(stop) -> None:
    """A busy process, as another job on the machine would be."""
    x = 0
    while not stop.is_set():
        x = (x * 1103515245 + 12345) % 2147483648


def threads_table(data: TireData) -> None:
    """The default model's steps/s for 1 and 2 threads, idle and beside one busy process."""
    import multiprocessing as mp

    print(f"{'threads':>8} {'idle':>8} {'beside one busy process':>24}")
    for threads in (1, 2):
        torch.set_num_threads(threads)
        idle = steps_per_second(data, "mlp", "meanfield", n=200)
        stop = mp.Event()
        burner = mp.Process(target=_burn, args=(stop,))
        burner.start()
        try:
            time.sleep(0.5)
            loaded = steps_per_second(data, "mlp", "meanfield", n=200)
        finally:
            stop.set()
            burner.join()
        print(f"{threads:>8} {idle:8.0f} {loaded:24.0f}")
    torch.set_num_threads(1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, default=Path("runs/paper"))
    ap.add_argument("--no-convergence", action="store_true")
    args = ap.parse_args()
    if not (args.data / "train.parquet").exists():
        cfg = SimConfig(scale="paper")
        write_dataset(args.data, *simulate_dataset(cfg, progress=False), tires=cfg.tires())
    torch.set_num_threads(1)  # as rfe train does
    data = TireData.from_frame(load_table(args.data / "train.parquet"))
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"train rows {len(data):,}, batch 1024")
    print(f"{'decoder':>8} {'elbo':>10} {'steps/s (median)':>17}")
    for decoder in ("mlp", "hybrid", "mf"):
        for elbo in ("meanfield", "trace"):
            print(f"{decoder:>8} {elbo:>10} {steps_per_second(data, decoder, elbo):17.0f}")
    threads_table(data)
    if args.no_convergence:
        return
    norm = Normalizer(2).fit(data.inputs, data.obs)
    model = build_model(ModelSpec(), norm)
    guide = build_guide(GuideSpec(), norm, model.prior, model.label_sigma)
    cfg = TrainConfig(progress=False)
    res = fit(model, guide, data, cfg)
    from rfe_pyro.inference.convergence import kept_val

    print(f"convergence (default TrainConfig, mlp, meanfield): {res.seconds:.0f} s, "
          f"{res.steps_run} steps, best at {res.best_step}, early stop {res.stopped_early}, "
          f"best validation -ELBO {kept_val(res.to_dict()):.3f} nats/row")


if __name__ == "__main__":
    main()
