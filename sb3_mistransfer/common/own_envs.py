"""
The environments ship as a top-level package named ``envs`` (``import envs`` registers the ``mistransfer/*`` ids),
a name other projects use too. Everything in sb3_mistransfer that imports ``envs`` goes through here first (the
package's ``__init__`` calls :func:`check_own_envs`), so another ``envs`` found first on ``sys.path`` is named in
a clear error instead of failing later as a missing ``envs.vec_env`` or an unregistered id.
"""

import importlib
from types import ModuleType

#: the attribute that marks sb3_mistransfer's ``envs`` package
MARKER = "MISTRANSFER_ENVS"


def check_own_envs() -> ModuleType:
    """
    :return: the ``envs`` package of sb3_mistransfer (imported, so its ids are registered)
    :raises ImportError: when the ``envs`` that Python finds is another project's
    """
    module = importlib.import_module("envs")
    if getattr(module, MARKER, False) is not True:
        where = getattr(module, "__file__", None) or list(getattr(module, "__path__", []))
        raise ImportError(
            f"the top-level module `envs` that Python imports ({where}) is not sb3_mistransfer's environments "
            "package (another project installs or provides an `envs` too, earlier on sys.path): run from a folder "
            "without an `envs` of its own, or reinstall sb3_mistransfer in a virtual environment without that project"
        )
    return module


__all__ = ["MARKER", "check_own_envs"]
