"""``python -m distill.fast``: compile every kernel of the fast path (or load it from numba's
disk cache) and print what it took: run it once after installing, before a sweep, or with
``NUMBA_CACHE_DIR`` set to an empty folder to measure a first compile."""

from __future__ import annotations

import time


def main() -> None:
    from distill.fast.batch import simulate_batch
    from mpc_smg.scenarios import get_scenario

    imported = time.perf_counter()
    scen = get_scenario("doorway").with_overrides(duration=0.2)
    for kind in ("livenet", "barriernet"):
        simulate_batch([scen], kind=kind)  # the batch kernels, the per-robot ones inside them
    from distill.runtime import make_distilled
    from mpc_smg.sim import simulate

    simulate(scen, [make_distilled("livenet", runtime="fast") for _ in scen.agents])
    done = time.perf_counter()
    print(f"fast path ready: kernels {done - imported:.2f} s (compiled, or loaded from "
          f"numba's disk cache); time the whole command for the start-up cost")


if __name__ == "__main__":
    main()
