"""ArviZ conversion of PolicyWalk runs, and NetCDF storage (part of the sampling layer).

A finished ``numpyro.infer.MCMC`` run becomes an ArviZ object through ArviZ's own
``from_numpyro`` (which adds the ``log_likelihood`` group — one value per draw of the
model's ``"demonstrations"`` site — and ``observed_data``), completed with what it lacks:

* ``posterior``: ``reward`` with dims ``(chain, draw, state)`` (``from_numpyro`` would call
  the dimension ``reward_dim_0``);
* ``sample_stats``: the kernel's extra fields, named after ArviZ's conventions where one
  exists (``accept_prob`` → ``acceptance_rate``; ``lp``, ``is_accepted`` unchanged) and kept
  as they are otherwise (``solver_called``, ``num_switches``, ``num_solver_calls``);
* optionally the demonstrations (``observed_data``: ``demo_states``, ``demo_actions``) and
  ``constant_data``.

Draws that are not an MCMC object (the arrays of :func:`birl.inference.run_policywalk` and
:func:`birl.inference.run_until_converged`, saved draws) go through ``from_dict`` with the same
names and dimensions; they have no ``log_likelihood`` group (the model and its arguments are
not part of those results).

ArviZ changed its data structure in 1.0: ArviZ 0.x returns an ``az.InferenceData``
(``az.from_dict(posterior=..., sample_stats=...)``, ``az.from_numpyro(mcmc)``); ArviZ 1.x
(``arviz_base``) returns an ``xarray.DataTree`` (``az.from_dict({"posterior": ...})``,
``az.from_numpyro(mcmc)``). The small layer below picks the call by ArviZ's major version;
the rest of the package reads groups through :func:`get_group`, which understands both.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import xarray as xr

__all__ = [
    "LOG_LIKELIHOOD_BUDGET",
    "SAMPLE_STATS_NAMES",
    "arviz_major_version",
    "get_group",
    "load_netcdf",
    "posterior_reward",
    "save_netcdf",
    "to_inference_data",
]

SAMPLE_STATS_NAMES = {"accept_prob": "acceptance_rate", "lp": "lp", "is_accepted": "is_accepted"}
"""Kernel extra field → ArviZ ``sample_stats`` name (other fields keep their names)."""

LOG_LIKELIHOOD_BUDGET = 5 * 10**7
"""Largest ``draws·S²`` for which :func:`to_inference_data` adds ``log_likelihood`` by default."""

_DEFAULT_DIMS = {
    "reward": ["state"],
    "true_reward": ["state"],
    "demo_states": ["pair"],
    "demo_actions": ["pair"],
}


# --------------------------------------------------------------------------- compatibility
def _import_arviz():
    """Import ``arviz`` without its 0.x announcement of the 1.0 refactor."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        import arviz

    return arviz


@dataclass(frozen=True)
class _ArviZ:
    """The few ArviZ entry points birl uses, with one calling convention."""

    module: Any
    major: int

    def from_dict(self, groups: dict, *, coords: dict, dims: dict):
        if self.major >= 1:
            return self.module.from_dict(groups, coords=coords, dims=dims)
        return self.module.from_dict(**groups, coords=coords, dims=dims)

    def from_numpyro(self, mcmc, *, coords: dict, dims: dict, log_likelihood: bool):
        """``from_numpyro(mcmc)``, or ``None`` when this ArviZ has no such converter."""
        convert = getattr(self.module, "from_numpyro", None)
        if convert is None:
            return None
        return convert(mcmc, coords=coords, dims=dims, log_likelihood=log_likelihood)

    def drop_empty(self, idata, name: str):
        """``idata`` without the zero-size variables of group ``name`` (the group goes when
        nothing is left): ``from_numpyro`` stores the ``"demonstrations"`` factor's empty
        ``obs`` as observed data."""
        group = get_group(idata, name)
        if group is None:
            return idata
        empty = [v for v in group.data_vars if group[v].size == 0]
        if not empty:
            return idata
        kept = group.drop_vars(empty)
        if self.major >= 1:
            if kept.data_vars:
                idata[name] = xr.DataTree(kept)
            else:
                del idata[name]
        elif kept.data_vars:
            setattr(idata, name, kept)
        else:
            delattr(idata, name)
        return idata

    def with_groups(self, idata, groups: dict, *, coords: dict, dims: dict):
        """``idata`` with the datasets of ``groups`` merged into (or added as) its groups."""
        extra = self.from_dict(groups, coords=coords, dims=dims)
        if self.major >= 1:
            for name in extra.children:
                new = extra[name].to_dataset()
                if name in idata.children:
                    new = idata[name].to_dataset().drop_vars(list(new.data_vars), errors="ignore")
                    new = new.merge(extra[name].to_dataset())
                idata[name] = xr.DataTree(new)
            return idata
        for name in extra.groups():
            new = getattr(extra, name)
            if name in idata.groups():
                old = getattr(idata, name)
                merged = old.drop_vars(list(new.data_vars), errors="ignore").merge(new)
                setattr(idata, name, merged)
            else:
                idata.add_groups({name: new})
        return idata

    def load(self, path: str):
        if self.major >= 1:
            with xr.open_datatree(path) as tree:
                return tree.load()
        return self.module.from_netcdf(path)

    def rhat(self, dataset: xr.Dataset) -> xr.Dataset:
        return self.module.rhat(dataset)

    def ess(self, dataset: xr.Dataset, method: str) -> xr.Dataset:
        return self.module.ess(dataset, method=method)

    def hdi(self, dataset: xr.Dataset, prob: float) -> tuple[xr.Dataset, xr.Dataset]:
        """Lower and upper bounds of the highest-density interval of probability ``prob``.

        ArviZ 0.x calls the argument ``hdi_prob`` and the bound dimension ``hdi``
        (``lower``/``higher``); ArviZ 1.x ``prob`` and ``ci_bound`` (``lower``/``upper``).
        """
        if self.major >= 1:
            bounds, dim = self.module.hdi(dataset, prob=prob), "ci_bound"
        else:
            bounds, dim = self.module.hdi(dataset, hdi_prob=prob), "hdi"
        return bounds.isel({dim: 0}, drop=True), bounds.isel({dim: -1}, drop=True)


def _arviz() -> _ArviZ:
    module = _import_arviz()
    return _ArviZ(module=module, major=_major(module.__version__))


def _major(version: str) -> int:
    head = str(version).split(".")[0]
    if not head.isdigit():
        raise ValueError(f"cannot read ArviZ's major version from {version!r}")
    return int(head)


def arviz_major_version() -> int:
    """Major version of the installed ArviZ (0 → ``InferenceData``, 1 → ``DataTree``)."""
    return _arviz().major


def get_group(idata, name: str) -> xr.Dataset | None:
    """Group ``name`` of an ``InferenceData`` or ``DataTree`` as an ``xarray.Dataset``.

    Returns ``None`` when the group is absent.
    """
    if isinstance(idata, xr.DataTree):
        if name not in idata.children:
            return None
        return idata[name].to_dataset()
    groups = getattr(idata, "groups", None)
    if callable(groups):
        return getattr(idata, name) if name in groups() else None
    raise TypeError(
        f"expected an arviz.InferenceData or an xarray.DataTree; got {type(idata).__name__}"
    )


# --------------------------------------------------------------------------- conversion
def _is_mcmc(obj) -> bool:
    from numpyro.infer import MCMC

    return isinstance(obj, MCMC)


def _as_chain_draw(name: str, value, group: str) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim < 2:
        raise ValueError(
            f"{group} variable {name!r} must have leading (chain, draw) dimensions; got shape "
            f"{arr.shape}. For one chain of draws use arr[None]"
        )
    return arr


def _rename_stats(stats: dict) -> dict:
    return {SAMPLE_STATS_NAMES.get(k, k): v for k, v in stats.items()}


def to_inference_data(
    source,
    *,
    sample_stats: dict | None = None,
    observed_data: dict | None = None,
    constant_data: dict | None = None,
    demos=None,
    coords: dict | None = None,
    dims: dict | None = None,
    log_likelihood: bool | None = None,
):
    """ArviZ object of a PolicyWalk run (``InferenceData`` on ArviZ 0.x, ``DataTree`` on 1.x).

    Parameters
    ----------
    source : numpyro.infer.MCMC, dict or numpy.ndarray
        A finished MCMC run (posterior from ``get_samples(group_by_chain=True)``, sample
        stats from ``get_extra_fields(group_by_chain=True)``); or a dict of posterior arrays
        of shape (chain, draw, ...) (e.g. saved draws), ``"reward"`` of shape
        (chain, draw, S); or that reward array itself.
    sample_stats : dict, optional
        Arrays of shape (chain, draw); for an MCMC source they replace the recorded fields
        of the same name. Kernel names are mapped by :data:`SAMPLE_STATS_NAMES`.
    observed_data, constant_data : dict, optional
        Extra groups (no chain/draw dimensions), e.g. ``{"true_reward": R}``.
    demos : birl.models.Demonstrations, optional
        Stored as ``observed_data`` variables ``demo_states`` and ``demo_actions`` (dim
        ``pair``, the flattened pairs).
    coords, dims : dict, optional
        ArviZ coordinates and dimension names, merged over the defaults
        (``reward`` → ``state``, ``state`` = 0..S-1).
    log_likelihood : bool, optional
        For an MCMC source: whether ``from_numpyro`` adds the ``log_likelihood`` group. It
        re-runs the model on every draw (with its own ``Q*``: the exact solve, whichever
        solver the chain used), vectorised over draws, which needs about ``draws·S²`` numbers
        of memory; the default (``None``) adds it when that is at most
        :data:`LOG_LIKELIHOOD_BUDGET`.

    Returns
    -------
    arviz.InferenceData or xarray.DataTree

    Examples
    --------
    >>> import numpy as np
    >>> idata = to_inference_data({"reward": np.zeros((2, 5, 3))},
    ...                           sample_stats={"accept_prob": np.ones((2, 5))})
    >>> get_group(idata, "posterior")["reward"].dims
    ('chain', 'draw', 'state')
    >>> list(get_group(idata, "sample_stats").data_vars)
    ['acceptance_rate']
    """
    mcmc = source if _is_mcmc(source) else None
    if mcmc is not None:
        posterior = {k: np.asarray(v) for k, v in source.get_samples(group_by_chain=True).items()}
        stats = {k: np.asarray(v) for k, v in source.get_extra_fields(group_by_chain=True).items()}
        stats = _rename_stats(stats)
        stats.update(_rename_stats(dict(sample_stats or {})))
    elif isinstance(source, dict):
        posterior = dict(source)
        stats = _rename_stats(dict(sample_stats or {}))
    elif isinstance(source, np.ndarray) or hasattr(source, "__array__"):
        arr = np.asarray(source)
        if arr.ndim != 3:
            raise ValueError(
                f"a reward array must have shape (chain, draw, S); got {arr.shape}. For one "
                "chain of draws use arr[None]"
            )
        posterior = {"reward": arr}
        stats = _rename_stats(dict(sample_stats or {}))
    else:
        raise TypeError(
            "to_inference_data expects a numpyro MCMC run, a dict of posterior arrays or a "
            f"(chain, draw, S) reward array; got {type(source).__name__}"
        )
    if not posterior:
        raise ValueError("the posterior is empty; expected at least the 'reward' variable")
    posterior = {k: _as_chain_draw(k, v, "posterior") for k, v in posterior.items()}
    stats = {k: _as_chain_draw(k, v, "sample_stats") for k, v in stats.items()}
    shapes = {k: v.shape[:2] for k, v in {**posterior, **stats}.items()}
    if len(set(shapes.values())) > 1:
        raise ValueError(
            "all posterior and sample_stats variables must share (chain, draw); got "
            + ", ".join(f"{k}: {s}" for k, s in shapes.items())
        )

    observed = dict(observed_data or {})
    if demos is not None:
        s, a = demos.pairs()
        observed.setdefault("demo_states", np.asarray(s))
        observed.setdefault("demo_actions", np.asarray(a))
    groups = {"posterior": posterior}
    if stats:
        groups["sample_stats"] = stats
    if observed:
        groups["observed_data"] = {k: np.asarray(v) for k, v in observed.items()}
    if constant_data:
        groups["constant_data"] = {k: np.asarray(v) for k, v in constant_data.items()}

    all_dims = {k: list(v) for k, v in _DEFAULT_DIMS.items()}
    all_dims.update({k: list(v) for k, v in (dims or {}).items()})
    present = {k for g in groups.values() for k in g}
    all_dims = {k: v for k, v in all_dims.items() if k in present}
    all_coords = {}
    if "reward" in posterior:
        all_coords["state"] = np.arange(posterior["reward"].shape[-1])
    all_coords.update(dict(coords or {}))
    az = _arviz()
    if mcmc is not None:
        if log_likelihood is None:
            size = int(np.prod(shapes["reward"])) if "reward" in shapes else 0
            n = posterior["reward"].shape[-1] if "reward" in posterior else 0
            log_likelihood = size * n * n <= LOG_LIKELIHOOD_BUDGET
        idata = az.from_numpyro(
            mcmc, coords=all_coords, dims=all_dims, log_likelihood=bool(log_likelihood)
        )
        if idata is not None:
            idata = az.drop_empty(idata, "observed_data")
            # from_numpyro has the posterior, its own sample stats and observed data; add the
            # kernel's renamed fields (and any replacements), the demonstrations and constants.
            extra = {k: v for k, v in groups.items() if k != "posterior"}
            if not extra:
                return idata
            return az.with_groups(idata, extra, coords=all_coords, dims=all_dims)
    return az.from_dict(groups, coords=all_coords, dims=all_dims)


def posterior_reward(source, var_name: str = "reward") -> np.ndarray:
    """Posterior reward draws as a numpy array of shape (chain, draw, S).

    ``source`` is an ``InferenceData``/``DataTree``, an MCMC run, a dict of posterior arrays,
    or an array of shape (chain, draw, S) or (draw, S) (one chain).
    """
    if isinstance(source, xr.DataTree) or callable(getattr(source, "groups", None)):
        post = get_group(source, "posterior")
        if post is None or var_name not in post:
            raise ValueError(f"the ArviZ object has no posterior variable {var_name!r}")
        da = post[var_name]
        extra = [d for d in da.dims if d not in ("chain", "draw")]
        return np.asarray(da.transpose("chain", "draw", *extra).values)
    if _is_mcmc(source):
        return np.asarray(source.get_samples(group_by_chain=True)[var_name])
    if isinstance(source, dict):
        if var_name not in source:
            raise ValueError(f"no posterior variable {var_name!r}; got {sorted(source)}")
        source = source[var_name]
    arr = np.asarray(source, dtype=float)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3:
        raise ValueError(
            f"reward draws must have shape (chain, draw, S) or (draw, S); got {arr.shape}"
        )
    return arr


# --------------------------------------------------------------------------- storage
def save_netcdf(idata, path) -> str:
    """Write an ``InferenceData``/``DataTree`` to a NetCDF file; returns the path."""
    if not (isinstance(idata, xr.DataTree) or callable(getattr(idata, "to_netcdf", None))):
        raise TypeError(
            f"expected an arviz.InferenceData or an xarray.DataTree; got {type(idata).__name__}"
        )
    path = os.fspath(path)
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    idata.to_netcdf(path)
    return path


def load_netcdf(path):
    """Read a file written by :func:`save_netcdf` (the installed ArviZ's object type)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no NetCDF file at {path!r}")
    return _arviz().load(path)
