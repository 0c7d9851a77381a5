"""Any PettingZoo parallel env through TorchRL's own ``PettingZooWrapper``, agents grouped by name."""

from __future__ import annotations

import functools
import importlib
import importlib.util
import pkgutil
import re
import site
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torchrl.envs import EnvBase, SerialEnv
from torchrl.envs.libs.pettingzoo import PettingZooWrapper

from marl_sp.building import check_bounds, check_node
from marl_sp.envs.magent import IMMORTAL_ENVS, MAGENT_ENVS, make_magent_parallel_env

#: Non-MAgent PettingZoo envs known by a short name: package and module stem (module paths work too).
#: The version suffix is not pinned: packages bump it (mpe2 1.2 renamed ``simple_tag_v3`` to ``_v4``).
PETTINGZOO_ENVS: dict[str, tuple[str, str]] = {
    "simple_tag": ("mpe2", "simple_tag"),
    "simple_adversary": ("mpe2", "simple_adversary"),
    "simple_spread": ("mpe2", "simple_spread"),
}
#: The packages an env may be imported from by module path, and only as installed in site-packages: an
#: env name is read from stored configs too, and ``python -m`` puts the working directory, where run dirs
#: live (``outputs/``), first on the import path.
ENV_PACKAGES = ("pettingzoo", "mpe2", "magent2")


def import_env_package(package_name: str | None, name: str):
    """One of ``ENV_PACKAGES``, imported only if it is found in site-packages; an error naming ``name`` if
    it is not one of them, or is found elsewhere first (a folder of that name in the working directory)."""
    if package_name not in ENV_PACKAGES:
        raise ValueError(
            f"Unknown env {name!r}; choices: {sorted(MAGENT_ENVS) + sorted(PETTINGZOO_ENVS)} or a module "
            f"path in an installed package of {list(ENV_PACKAGES)}, e.g. 'pettingzoo.butterfly.pistonball_v6'"
        )
    spec = importlib.util.find_spec(package_name)  # where the import would load it from, without running it
    if spec is None:
        raise ValueError(f"env {name!r} needs the package {package_name!r}, which is not installed")
    installed = [Path(p).resolve() for p in [*site.getsitepackages(), site.getusersitepackages()]]
    origin = Path(spec.origin).resolve() if spec.origin else None  # None: a namespace package, any folder
    if origin is None or not any(origin.is_relative_to(folder) for folder in installed):
        raise ValueError(
            f"env {name!r}: the package {package_name!r} would be imported from "
            f"{origin or list(spec.submodule_search_locations or [])}, not from site-packages "
            f"{[str(p) for p in installed]}: it is not imported"
        )
    return importlib.import_module(package_name)


#: The smallest count of agents (or obstacles) each short-named env's keywords may give.
MIN_COUNTS: dict[str, dict[str, int]] = {
    "simple_tag": {"num_good": 1, "num_adversaries": 1, "num_obstacles": 0},
    "simple_adversary": {"N": 1},
    "simple_spread": {"N": 1},
}
#: The largest count each of those keywords may give: an MPE world's step and observations grow with the
#: square of its entities (every agent observes every other), and 300 agents took 18 s for a reset and one
#: step (mpe2 1.2); far above any MPE study's few.
MAX_COUNT = 100


def resolve_module(name: str) -> str:
    """The module path of a short-named env: the highest ``<stem>_vN`` its installed package provides."""
    package_name, stem = PETTINGZOO_ENVS[name]
    try:
        package = import_env_package(package_name, name)
    except ImportError as err:
        raise ValueError(f"env {name!r} needs the package {package_name!r}: {err}") from err
    modules = [m.name for m in pkgutil.iter_modules(package.__path__)]
    versions = {int(m.group(1)): n for n in modules if (m := re.fullmatch(rf"{stem}_v(\d+)", n))}
    if not versions:
        envs = sorted(n for n in modules if re.fullmatch(r".+_v\d+", n))
        raise ValueError(
            f"env {name!r}: the installed {package_name} has no module {stem}_vN; it has {envs} "
            f"(pass one as a module path, e.g. env.name={package_name}.{envs[0] if envs else '...'})"
        )
    return f"{package_name}.{versions[max(versions)]}"


def pettingzoo_env_class(name: str):
    """The env class behind a short-named env's ``parallel_env`` (which takes ``**kwargs``): its
    keywords and their defaults are the env's."""
    module = importlib.import_module(resolve_module(name))
    return getattr(module, "raw_env", module.parallel_env)


def make_parallel_env(name: str, **env_kwargs: Any):
    """A PettingZoo parallel env by short name (MAgent2 or MPE) or by module path (``pkg.module_v1``) in
    an installed package of ``ENV_PACKAGES``."""
    if name in MAGENT_ENVS:
        return make_magent_parallel_env(name, **env_kwargs)
    check_pettingzoo_name(name)
    module_path = resolve_module(name) if name in PETTINGZOO_ENVS else str(name)
    try:
        import_env_package(module_path.split(".")[0] if "." in module_path else None, name)
        module = importlib.import_module(module_path)
    except ImportError as err:
        raise ValueError(
            f"Cannot import PettingZoo env module {module_path!r} for env {name!r}: {err}"
        ) from err
    try:
        return module.parallel_env(**env_kwargs)
    except TypeError as err:
        raise ValueError(f"PettingZoo env {name!r} rejected keyword(s) {sorted(env_kwargs)}: {err}") from err


def check_pettingzoo_name(name: str) -> None:
    """A short-named env or a module path (``pkg.module_v1``), else an error naming the choices."""
    if name not in MAGENT_ENVS and name not in PETTINGZOO_ENVS and "." not in str(name):
        raise ValueError(
            f"env.name={name!r}: must be one of {sorted(MAGENT_ENVS) + sorted(PETTINGZOO_ENVS)} "
            "or a PettingZoo module path such as 'pettingzoo.butterfly.pistonball_v6'"
        )


def check_pettingzoo_config(env: Mapping[str, Any], known: list[Callable]) -> None:
    """A PettingZoo env's keywords that are not MAgent2's: no ``map_size``; for a short-named env, only
    its env class's keywords (and those of ``known``, its callers), of their defaults' types, and counts
    of agents within ``MIN_COUNTS`` and ``MAX_COUNT``."""
    name = env["name"]
    if env.get("map_size") is not None:
        raise ValueError(
            f"env.map_size={env['map_size']}: a MAgent2 key, and env {name!r} is no MAgent2 env "
            "(experiment=smoke sets it: that preset is for MAgent2 envs; shorten another env's run "
            "with total_env_steps)"
        )
    if name not in PETTINGZOO_ENVS:
        return  # a module path: the env names any keyword it does not take
    check_node(env, pettingzoo_env_class(name), "env.", known=[*known, make_pettingzoo_env])
    for key, low in MIN_COUNTS.get(name, {}).items():
        if env.get(key) is not None:
            check_bounds(
                f"env.{key}",
                env[key],
                low,
                MAX_COUNT,
                "the fewest the env takes",
                "an MPE world's step grows with the square of its agents",
            )


class PettingZooBatch(SerialEnv):
    """``SerialEnv`` of identical ``PettingZooWrapper`` worlds that answers for the batch as one env.

    A plain ``SerialEnv`` forwards attribute reads to its workers and returns one value per world (a list
    of ``group_map`` dicts); every world here is built by the same function, so the batch has the one
    ``group_map`` and episode length the native backend has.
    """

    def _first_world(self) -> PettingZooWrapper:
        if self.is_closed:
            self.start()
        return self._envs[0]

    @functools.cached_property
    def group_map(self) -> dict[str, list[str]]:
        return self._first_world().group_map

    @functools.cached_property
    def max_cycles(self) -> int | None:
        """The episode length (``max_cycles``) of the PettingZoo env, None if it has none."""
        return getattr(self._first_world()._env.unwrapped, "max_cycles", None)


def make_pettingzoo_env(
    name: str,
    *,
    num_envs: int = 1,
    seed: int | None = 0,
    device: str | torch.device = "cpu",
    return_state: bool = False,
    use_mask: bool | None = None,
    **env_kwargs: Any,
) -> EnvBase:
    """``num_envs`` stock ``PettingZooWrapper`` envs in a ``PettingZooBatch`` (batch size ``[num_envs]``)."""
    if use_mask is None:
        use_mask = name in MAGENT_ENVS and name not in IMMORTAL_ENVS
    make_parallel_env(name, **env_kwargs).close()  # fail here, in this process, on bad keywords

    def make_one() -> EnvBase:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
            return PettingZooWrapper(
                env=make_parallel_env(name, **env_kwargs),
                return_state=return_state,
                use_mask=use_mask,
                categorical_actions=True,
                done_on_any=False,
                device=device,
            )

    env = PettingZooBatch(num_envs, make_one, device=device)
    if seed is not None:
        env.set_seed(seed)
    return env
