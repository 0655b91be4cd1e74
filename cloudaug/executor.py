"""Where the work of `generate` runs: in this process (`local`) or on Ray (`ray`).

Both offer `map(fn, items, shared)`: call fn(item, shared) for every item and return the
results in item order; and `map_then(...)`, a map whose every result fans out into tasks of
a second function as soon as it is ready (a drive's synthesis starts while other drives
are still in SfM, so no worker idles at the barrier between the stages). The pipeline
never sees which one it got, and since every task's randomness comes from its own (seed,
frame, offset), the two give identical datasets.
"""
from __future__ import annotations

import os
import sys
from typing import Any, Callable, Protocol, Sequence

from tqdm.auto import tqdm

from cloudaug import CloudaugError

EXECUTORS = ("local", "ray")


class Executor(Protocol):
    name: str

    def map(self, fn: Callable, items: Sequence, shared: Any = None, desc: str = "") -> list: ...

    def map_then(self, fn: Callable, items: Sequence, shared: Any, then: Callable,
                 expand: Callable[[int, Any], list], desc: str = "", then_desc: str = "") -> tuple[list, list]:
        """fn(item, shared) for every item; once result r of item i is in, then(x, (r, shared))
        for every x of expand(i, r). Returns fn's results in item order and, per item, then's
        results in expand's order."""
        ...

    def close(self) -> None: ...


_ACTIVE: list[Executor] = []    # executors made by make_executor and not yet closed, newest last


class LocalExecutor:
    name = "local"

    def __init__(self, progress: bool = True):
        self.progress = progress

    def map(self, fn: Callable, items: Sequence, shared: Any = None, desc: str = "") -> list:
        if len(items) <= 1:
            return [fn(it, shared) for it in items]
        return [fn(it, shared) for it in tqdm(items, desc=desc, disable=not self.progress)]

    def map_then(self, fn, items, shared, then, expand, desc="", then_desc=""):
        first = self.map(fn, items, shared, desc)
        second = [self.map(then, expand(i, r), (r, shared), then_desc) for i, r in enumerate(first)]
        return first, second

    def close(self) -> None:
        _forget(self)


class RayExecutor:
    """One Ray task per item; `shared` goes into the object store once."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None, progress: bool = True):
        try:
            import ray
        except ImportError:
            raise CloudaugError("--executor ray needs Ray: pip install 'cloudaug[ray]'") from None
        self.ray = ray
        self.progress = progress
        self._owns = not ray.is_initialized()
        if self._owns:
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
            if address:
                kwargs["address"] = address
            else:
                kwargs["num_cpus"] = num_cpus or os.cpu_count()
            try:
                ray.init(**kwargs)
            except Exception as e:  # ConnectionError, RuntimeError, ... from inside Ray
                raise CloudaugError(f"cannot start or reach Ray (address={address or 'local'}): {e}") from None

    def map(self, fn: Callable, items: Sequence, shared: Any = None, desc: str = "") -> list:
        ray = self.ray
        remote = ray.remote(num_cpus=1)(fn)
        ref = ray.put(shared)
        futures = [remote.remote(it, ref) for it in items]
        out = [None] * len(futures)
        index = {f: i for i, f in enumerate(futures)}
        pending = list(futures)
        with tqdm(total=len(futures), desc=desc, disable=not self.progress) as bar:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for f in done:
                    out[index[f]] = ray.get(f)
                    bar.update(1)
        return out

    def map_then(self, fn, items, shared, then, expand, desc="", then_desc=""):
        ray = self.ray
        remote, remote_then = ray.remote(num_cpus=1)(fn), ray.remote(num_cpus=1)(then)
        ref = ray.put(shared)
        first: list = [None] * len(items)
        second: list = [None] * len(items)
        where: dict = {remote.remote(it, ref): (i, None) for i, it in enumerate(items)}   # future -> (item, sub)
        pending = list(where)
        with tqdm(total=len(items), desc=desc, disable=not self.progress) as bar, \
                tqdm(total=0, desc=then_desc, disable=not self.progress) as bar_then:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for f in done:
                    i, j = where.pop(f)
                    if j is not None:
                        second[i][j] = ray.get(f)
                        bar_then.update(1)
                        continue
                    first[i] = ray.get(f)
                    bar.update(1)
                    subs = expand(i, first[i])
                    second[i] = [None] * len(subs)
                    bar_then.total += len(subs)
                    bar_then.refresh()
                    if subs:           # queued behind the first stage's tasks still waiting (Ray runs FIFO)
                        r_ref = ray.put((first[i], shared))
                        new = {remote_then.remote(x, r_ref): (i, k) for k, x in enumerate(subs)}
                        where.update(new)
                        pending.extend(new)
        return first, second

    def close(self) -> None:
        _forget(self)
        if self._owns:
            self.ray.shutdown()


def make_executor(name: str = "local", address: str | None = None, num_cpus: int | None = None,
                  progress: bool = True) -> Executor:
    ex: Executor
    if name == "local":
        ex = LocalExecutor(progress)
    elif name == "ray":
        ex = RayExecutor(address, num_cpus, progress)
    else:
        raise CloudaugError(f"unknown executor {name!r} (choose from {', '.join(EXECUTORS)})")
    _ACTIVE.append(ex)
    return ex


def _forget(ex: Executor) -> None:
    if ex in _ACTIVE:
        _ACTIVE.remove(ex)


def current_executor(progress: bool = True) -> Executor:
    """The executor of the run in progress, for a stage that splits its own work into tasks
    (the windows of windowed SfM): the one `make_executor` made last and not yet closed; in
    a Ray worker (a task of `--executor ray`) Ray itself, so the tasks go to the cluster the
    worker belongs to; else this process."""
    if _ACTIVE:
        return _ACTIVE[-1]
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        return RayExecutor(progress=progress)       # joins the running Ray (owns nothing)
    return LocalExecutor(progress)
