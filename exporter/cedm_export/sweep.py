"""`python -m cedm_export sweep --grid study/grid.toml [--address ADDR]`: a study's trials on Ray.

Each Ray task is one segment of one trial (`study.run_segment`: train to the next evaluation
point, export, `cedm eval`, append the results). A trial has at most one segment in flight, and
the next segment goes to the earliest cell of the grid with a trial left, and within it to the
trial with the fewest steps done: the grid's cells run in the order written, and the learning
curves of one cell advance together, so a stop at any moment leaves them level. A cell with
`lead = N` runs ahead of every cell until its trials have N steps (`order`). Without `--address` Ray starts a
local runtime of `--lanes` CPUs (one training thread each); with it, the tasks go to that cluster,
whose workers need this repository at the same path (the datasets, the cedm binary).
"""

import sys
import time

from .study import Study, load_grid, progress


def sweep(grid, root=".", address=None, lanes=1, cedm="target/release/cedm", out=sys.stderr, max_segments=None):
    """Run every unfinished segment of the grid; returns the number of segments run."""
    import ray

    trials, data = load_grid(grid)
    study = Study(root, data=data, cedm=cedm)
    for t in trials:  # a missing dataset is said before Ray starts
        study.dataset(t)
    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(num_cpus=lanes, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        return _drive(ray, study, trials, out, max_segments)
    finally:
        ray.shutdown()


def order(todo, done, trials):
    """The trials of `todo` in the order their next segments go: first those short of their
    cell's `lead`, then cell by cell as the grid writes them; within each, the fewest steps
    `done` (trial id -> steps) first (the seeds advance level), or with the cell's `in_turn` the
    most (a started trial finishes before the next starts), then the grid's order."""

    def key(t):
        within = -done[t.id] if t.in_turn else done[t.id]
        return (-1 if done[t.id] < t.lead else t.cell, within, trials.index(t))

    return sorted(todo, key=key)


def _drive(ray, study, trials, out, max_segments):
    from .study import run_segment

    task = ray.remote(num_cpus=1, max_retries=0)(run_segment)
    capacity = max(int(ray.cluster_resources().get("CPU", 1)), 1)
    in_flight = {}  # ObjectRef -> trial
    ran, seconds_per_step, t_start = 0, [], time.perf_counter()

    def report(extra=""):
        done, left, finished = progress(study, trials)
        eta = ""
        if seconds_per_step:
            rate = sum(seconds_per_step) / len(seconds_per_step)
            steps_left = sum(t.steps - study.done_steps(t) for t in trials)
            eta = f", about {steps_left * rate / capacity / 3600:.1f} h left at {rate * 1000:.0f} ms a step"
        out.write(
            f"sweep: {finished}/{len(trials)} trials finished; segments {done} done, {len(in_flight)} running, "
            f"{left - len(in_flight)} waiting{eta}{extra}\n"
        )
        out.flush()

    first = True
    while True:
        busy = set(in_flight.values())
        idle = [t for t in trials if not study.finished(t) and t.id not in busy]
        todo = order(idle, {t.id: study.done_steps(t) for t in idle}, trials)
        while todo and len(in_flight) < capacity and (max_segments is None or ran + len(in_flight) < max_segments):
            t = todo.pop(0)
            in_flight[task.remote(study, t)] = t.id
        if first:
            report()
            first = False
        if not in_flight:
            break
        ready, _ = ray.wait(list(in_flight), num_returns=1)
        tid = in_flight.pop(ready[0])
        _, steps, seconds, trained = ray.get(ready[0])
        ran += 1
        if seconds > 0 and trained > 0:
            seconds_per_step.append(seconds / trained)
        report(f" (last: {tid} to {steps} steps in {seconds / 60:.1f} min)")
    out.write(f"sweep: done in {(time.perf_counter() - t_start) / 60:.1f} min, {ran} segments run\n")
    return ran
