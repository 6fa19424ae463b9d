#!/usr/bin/env python3
"""Side by side with the peers: scikit-learn (and ONNX Runtime) against damage-monitor's tick.

Trains scikit-learn PCA + RandomForestClassifier with the paper's hyper-parameters (read from
the export's meta.json) on the exported training windows, reports the accuracy on the exported
test windows, times per-tick prediction one window at a time (a 1-row array through
pca.transform + rf.predict_proba, single-threaded, many repetitions), optionally the same
pipeline converted to ONNX and run by ONNX Runtime, and in the same run calls
`<binary> bench --json` for damage-monitor's scorer tick. Prints one table.

    python compare.py EXPORT_DIR path/to/damage-monitor [--reps 2000] [--json out.json]

EXPORT_DIR is written by `damage-monitor export-windows --out EXPORT_DIR` (library:
damage_monitor::train::export::export_windows). See README.md beside this file.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import sklearn
from sklearn.decomposition import PCA
from sklearn.ensemble import RandomForestClassifier
from threadpoolctl import threadpool_limits


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def quantiles_us(ns: list[int]) -> tuple[float, float, float]:
    a = np.asarray(ns, dtype=np.float64) / 1e3
    return float(np.median(a)), float(np.quantile(a, 0.99)), float(a.max())


def time_per_tick(predict, rows: np.ndarray, reps: int, warmup: int) -> tuple[float, float, float]:
    """Median, p99 and max wall time of predict(row) in microseconds, one 1-row call at a time,
    cycling through `rows`."""
    for i in range(warmup):
        predict(rows[i % len(rows)])
    ns = []
    clock = time.perf_counter_ns
    for i in range(reps):
        x = rows[i % len(rows)]
        t0 = clock()
        predict(x)
        ns.append(clock() - t0)
    return quantiles_us(ns)


def run_damage_monitor(binary: str, ticks: int, model: str | None) -> dict:
    cmd = [binary, "bench", "--json", "--seconds", "0", "--ticks", str(ticks)]
    if model:
        cmd += ["--model", model]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("export_dir", type=Path, help="directory written by damage-monitor export-windows")
    ap.add_argument("binary", help="the damage-monitor binary (e.g. target/release/damage-monitor)")
    ap.add_argument("--reps", type=int, default=2000, help="timed 1-row predictions per peer (default 2000)")
    ap.add_argument("--warmup", type=int, default=50, help="untimed predictions first (default 50)")
    ap.add_argument("--ticks", type=int, default=20000, help="ticks of `damage-monitor bench` (default 20000)")
    ap.add_argument("--model", help="model file for `damage-monitor bench` (default: the embedded one)")
    ap.add_argument("--svd-solver", default="full", help="sklearn PCA svd_solver (default full: exact)")
    ap.add_argument("--no-onnx", action="store_true", help="skip ONNX Runtime even if installed")
    ap.add_argument("--json", type=Path, help="also write the results here as JSON")
    args = ap.parse_args()
    if args.reps < 1 or args.warmup < 0 or args.ticks < 1:
        ap.error("--reps and --ticks must be at least 1, --warmup at least 0")

    t_start = time.perf_counter()
    meta = json.loads((args.export_dir / "meta.json").read_text())
    hp = meta["hyperparameters"]
    seed = int(hp["forest_seed"]) % (2**32)
    X_train = np.load(args.export_dir / "X_train.npy")
    y_train = np.load(args.export_dir / "y_train.npy")
    X_test = np.load(args.export_dir / "X_test.npy")
    y_test = np.load(args.export_dir / "y_test.npy")
    d = meta["n_features"]
    assert X_train.shape == (meta["train"]["windows"], d) and X_train.dtype == np.float32, X_train.shape
    assert X_test.shape == (meta["test"]["windows"], d), X_test.shape
    print(
        f"export {args.export_dir}: {X_train.shape[0]} training and {X_test.shape[0]} test windows of "
        f"{d} features ({meta['feature_kind']}, {meta['sample_rate_hz']:g} Hz, {meta['window_s']:g} s), seed {meta['seed']}"
    )
    if not meta.get("shipped_model", {}).get("same_training_windows", False) and not args.model:
        print(
            "warning: these windows are not the shipped model's training windows; "
            "pass --model with a model trained on them for a like-for-like tick",
            file=sys.stderr,
        )

    n_comp, n_trees, mtry = int(hp["n_components"]), int(hp["n_trees"]), int(hp["mtry"])
    print(
        f"hyper-parameters: PCA {n_comp} components (centred, unscaled), random forest {n_trees} trees, "
        f"mtry {mtry}, min node size {hp['min_node_size']}, bootstrap, gini; random_state {seed}"
    )

    t0 = time.perf_counter()
    pca = PCA(n_components=n_comp, svd_solver=args.svd_solver, random_state=seed)
    Z_train = pca.fit_transform(X_train)
    t_pca = time.perf_counter() - t0
    t0 = time.perf_counter()
    rf = RandomForestClassifier(
        n_estimators=n_trees,
        criterion="gini",
        max_features=mtry,
        min_samples_split=2,
        min_samples_leaf=max(1, int(hp["min_node_size"])),
        bootstrap=True,
        oob_score=True,
        n_jobs=-1,
        random_state=seed,
    )
    rf.fit(Z_train, y_train)
    t_rf = time.perf_counter() - t0
    del Z_train
    cpve = float(np.sum(pca.explained_variance_ratio_))
    acc = float("nan")
    if len(X_test):
        acc = float(np.mean(rf.predict(pca.transform(X_test)) == y_test))
    n_nodes = int(sum(e.tree_.node_count for e in rf.estimators_))
    print(
        f"scikit-learn {sklearn.__version__}: PCA fit {t_pca:.1f} s (CPVE {cpve:.4f}), forest fit {t_rf:.1f} s "
        f"({n_nodes} nodes, OOB error {1 - rf.oob_score_:.4f}); test-window accuracy {acc:.4f}"
    )

    rng = np.random.default_rng(seed)
    pool = X_test if len(X_test) else X_train
    idx = rng.choice(len(pool), size=min(len(pool), 512), replace=False)
    rows = [np.ascontiguousarray(pool[i : i + 1]) for i in idx]

    rf.n_jobs = 1  # one window per tick: joblib's threads only add overhead

    def sk_predict(x):
        return rf.predict_proba(pca.transform(x))

    results = []
    with threadpool_limits(limits=1):
        sk = time_per_tick(sk_predict, rows, args.reps, args.warmup)
    results.append({"peer": f"scikit-learn {sklearn.__version__} (PCA.transform + RF.predict_proba)", "median_us": sk[0], "p99_us": sk[1], "max_us": sk[2], "accuracy": acc})

    onnx_note = None
    if not args.no_onnx:
        try:
            import onnxruntime as ort
            from skl2onnx import to_onnx
            from sklearn.pipeline import Pipeline
        except ImportError as e:
            onnx_note = f"ONNX Runtime skipped: {e}"
        else:
            t0 = time.perf_counter()
            pipe = Pipeline([("pca", pca), ("rf", rf)])
            onx = to_onnx(pipe, X_train[:1], options={id(rf): {"zipmap": False}}, target_opset={"": 17, "ai.onnx.ml": 3})
            so = ort.SessionOptions()
            so.intra_op_num_threads = 1
            so.inter_op_num_threads = 1
            so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
            sess = ort.InferenceSession(onx.SerializeToString(), so, providers=["CPUExecutionProvider"])
            t_conv = time.perf_counter() - t0
            name = sess.get_inputs()[0].name
            prob_out = [o.name for o in sess.get_outputs()][1]
            onnx_acc = float("nan")
            if len(X_test):
                p = np.concatenate([sess.run([prob_out], {name: X_test[i : i + 256]})[0] for i in range(0, len(X_test), 256)])
                onnx_acc = float(np.mean(np.argmax(p, axis=1) == y_test))
                agree = float(np.max(np.abs(p[:256] - rf.predict_proba(pca.transform(X_test[:256])))))
                print(f"ONNX Runtime {ort.__version__}: converted in {t_conv:.1f} s; test-window accuracy {onnx_acc:.4f}; largest probability difference to scikit-learn {agree:.2g}")
            ox = time_per_tick(lambda x: sess.run([prob_out], {name: x}), rows, args.reps, args.warmup)
            results.append({"peer": f"ONNX Runtime {ort.__version__} (skl2onnx, 1 thread)", "median_us": ox[0], "p99_us": ox[1], "max_us": ox[2], "accuracy": onnx_acc})
    else:
        onnx_note = "ONNX Runtime skipped (--no-onnx)"
    if onnx_note:
        print(onnx_note)

    dm = run_damage_monitor(args.binary, args.ticks, args.model)
    alone = dm["scorer_alone"]
    dm_med = float(alone["median_us"])
    m = dm["model"]
    print(
        f"damage-monitor bench: model {m['components']} components, {m['trees']} trees, {m['features']} features; "
        f"scorer tick alone over {alone['ticks']} ticks"
    )
    results.insert(0, {"peer": "damage-monitor (whole scorer tick)", "median_us": dm_med, "p99_us": float(alone["p99_us"]), "max_us": float(alone["max_us"]), "accuracy": None})

    print()
    print(f"machine: {cpu_model()}, {os.cpu_count()} logical CPUs, {platform.system()} {platform.release()}, Python {platform.python_version()}, numpy {np.__version__}; {datetime.date.today().isoformat()}")
    w = max(len(r["peer"]) for r in results)
    print(f"| {'peer':<{w}} | median us/tick | p99 us/tick | ratio to damage-monitor |")
    print(f"|{'-' * (w + 2)}|---------------:|------------:|------------------------:|")
    for r in results:
        r["ratio"] = r["median_us"] / dm_med
        print(f"| {r['peer']:<{w}} | {r['median_us']:14.1f} | {r['p99_us']:11.1f} | {r['ratio']:22.1f}x |")
    print(
        "(damage-monitor's tick includes the window copy, the features, the projection, the forest and the rule; "
        "the peers' time is the projection and the forest alone, on ready feature vectors)"
    )
    wall = time.perf_counter() - t_start
    print(f"wall time {wall:.1f} s")
    if args.json:
        args.json.write_text(json.dumps({
            "date": datetime.date.today().isoformat(), "cpu": cpu_model(), "cpus": os.cpu_count(),
            "export": str(args.export_dir), "meta": {k: meta[k] for k in ("seed", "n_features", "feature_kind", "sample_rate_hz", "window_s")},
            "hyperparameters": hp, "sklearn_fit_s": {"pca": t_pca, "forest": t_rf}, "accuracy": acc,
            "results": results, "damage_monitor_bench": dm, "onnx_note": onnx_note, "wall_s": wall,
        }, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
