"""Scale benchmark (issue 4): erakit's ERA against python-control's on the same Markov data, huge
Hankel matrices, many sensors, and the whole identify path's memory against the record length.

Run: python3 benchmarks/scale.py [--big-blocks 100000] [--record-samples 2000 20000 200000]

Each case runs in this process one after the other; time is wall clock (best of
`--repeat` untraced runs), peak memory is tracemalloc's peak of the allocations made
during one more, traced, run (numpy reports its buffers to tracemalloc). python-control's `eigensys_realization`
forms the dense Hankel matrix and takes a full SVD; it is only run where it fits.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import numpy as np

import erakit as ek
from erakit.benchmark import cooling_plant, simulate_step_tests


def measure(fn, repeat=1):
    """Best wall time of ``repeat`` untraced runs, then the peak of one traced run.

    tracemalloc slows every allocation, so time and memory come from separate runs.
    """
    best = np.inf
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    tracemalloc.start()
    fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return out, best, peak / 2 ** 20


def random_mimo(p, q, n, seed=0):
    rng = np.random.default_rng(seed)
    lam = rng.uniform(0.90, 0.995, n // 2) * np.exp(1j * rng.uniform(0.05, 0.6, n // 2))
    A = np.zeros((n, n))
    for i, z in enumerate(lam):
        A[2 * i: 2 * i + 2, 2 * i: 2 * i + 2] = [[z.real, -z.imag], [z.imag, z.real]]
    return ek.StateSpaceModel(A, rng.normal(size=(n, q)), rng.normal(size=(p, n)), np.zeros((p, q)), dt=1.0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--big-blocks", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--record-samples", type=int, nargs="*", default=[2000, 20000],
                    help="record lengths of the identify-path memory rows")
    args = ap.parse_args()
    try:
        import control
    except ImportError:
        control = None
    plant = cooling_plant(dt=1.0)
    print(f"{'case':46s} {'erakit s':>9s} {'MiB':>7s} {'control s':>10s} {'MiB':>7s} {'speed-up':>9s}  check")

    h = plant.markov_parameters(2001)
    res, t_e, m_e = measure(lambda: ek.era(h, order=6, rows=1000, cols=1000), args.repeat)
    err = np.max(np.abs(np.sort(res.model.poles().real) - np.sort(plant.poles().real)) / np.sort(plant.poles().real))
    t_c = m_c = float("nan")
    if control is not None:
        Y = h.transpose(1, 2, 0)
        (_, _), t_c, m_c = measure(lambda: control.eigensys_realization(Y, 6, m=1000, n=1000, dt=1.0), 1)
    print(f"{'paper size 2x2, 1000 x 1000 blocks, order 6':46s} {t_e:9.4f} {m_e:7.1f} {t_c:10.3f} {m_c:7.1f} "
          f"{t_c / t_e:8.0f}x  pole rel. error {err:.1e}")

    d = ek.era(h, order=6, rows=300, cols=300, svd="dense")
    r = ek.era(h, order=6, rows=300, cols=300, svd="randomized")
    sv_err = np.max(np.abs(r.singular_values[:6] / d.singular_values[:6] - 1))
    p_err = np.max(np.abs(np.sort(r.model.poles().real) / np.sort(d.model.poles().real) - 1))
    print(f"{'dense vs randomized engine, 300 x 300 blocks':46s} singular values {sv_err:.1e}, poles {p_err:.1e} "
          "(targets 1e-10, 1e-9)")

    nb = args.big_blocks
    # a long record with noise (10 % of the impulse-response RMS over its first 2000 samples), so
    # that 20 singular triplets exist; order 20 as asked, on a 200,001-sample Markov sequence
    hb = plant.markov_parameters(2 * nb + 1)
    rms = np.sqrt(np.mean(hb[:2000] ** 2, axis=0))
    hb = hb + 0.1 * rms * np.random.default_rng(0).standard_normal(hb.shape)
    res, t_e, m_e = measure(lambda: ek.era(hb, order=20, rows=nb, cols=nb), 1)
    s20 = res.singular_values[:20]
    print(f"{f'2x2, {nb} x {nb} blocks, top 20 triplets + model':46s} {t_e:9.3f} {m_e:7.1f} {'-':>10s} {'-':>7s} "
          f"{'-':>9s}  residual {res.svd_residual:.1e}; s_6 {s20[5]:.4g}")

    # the whole identify path (Markov parameters, dead times, ERA, order scan, refinement, fits) on
    # the same 2000 s step test sampled ever faster: peak memory should grow like the record
    per = []
    for n in args.record_samples:
        dt = 3000.0 / n
        tests = simulate_step_tests(noise="measurement", level=0.02, seed=0, n_samples=n, dt=dt)
        ident, t_i, m_i = measure(lambda: ek.identify(tests), 1)
        fit = ek.step_fit(ident.model, cooling_plant(dt=dt)).min()
        per.append(m_i / n)
        print(f"{f'identify, 2 step tests of {n} samples (dt {dt:.3g} s)':46s} {t_i:9.3f} {m_i:7.1f} {'-':>10s} "
              f"{'-':>7s} {'-':>9s}  {1e3 * m_i / n:.1f} KiB/sample; order {ident.model.n_states}, fit {fit:.2f} %")

    big = random_mimo(64, 4, 40)
    hm = big.markov_parameters(4001)
    res, t_e, m_e = measure(lambda: ek.era(hm, order=40, rows=2000, cols=2000), 1)
    err = np.max(np.abs(np.sort(np.abs(res.model.poles())) - np.sort(np.abs(big.poles()))))
    print(f"{'64 out x 4 in, 2000 x 2000 blocks, order 40':46s} {t_e:9.3f} {m_e:7.1f} {'-':>10s} {'-':>7s} "
          f"{'-':>9s}  max |pole| error {err:.1e}")


if __name__ == "__main__":
    main()
