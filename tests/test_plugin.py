"""The installed plugin as LeRobot sees it: discovery, registration, and no generic top-level names."""

import importlib.metadata
import json
import subprocess
import sys
from pathlib import Path

import pytest


def _run_isolated(code: str, tmp_path: Path) -> str:
    """Run ``code`` in a fresh interpreter outside the checkout, so only the installed package counts."""
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300, check=False
    )
    assert out.returncode == 0, out.stderr[-4000:]
    return out.stdout.strip().splitlines()[-1]


def test_distribution_name_is_discoverable():
    dist = importlib.metadata.distribution("lerobot_policy_egoavflow")
    # LeRobot matches the raw metadata Name against the prefix `lerobot_policy_` (underscores).
    assert dist.metadata["Name"] == "lerobot_policy_egoavflow"


@pytest.mark.slow
def test_register_third_party_plugins_imports_and_registers(tmp_path):
    code = (
        "import json, sys\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "register_third_party_plugins()\n"
        "from lerobot.configs.policies import PreTrainedConfig\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "print(json.dumps({'imported': 'lerobot_policy_egoavflow' in sys.modules,\n"
        "  'policy': 'egoavflow' in PreTrainedConfig.get_known_choices(),\n"
        "  'env': 'egoavflow' in EnvConfig.get_known_choices()}))\n"
    )
    result = json.loads(_run_isolated(code, tmp_path))
    assert result == {"imported": True, "policy": True, "env": True}


def test_no_generic_top_level_modules_installed(tmp_path):
    # `tests` is left out: draccus itself installs a top-level `tests` package.
    code = (
        "import importlib.util, json\n"
        "names = ['conversion', 'policies', 'configs', 'benchmarks']\n"
        "print(json.dumps({n: importlib.util.find_spec(n) is not None for n in names}))\n"
    )
    found = json.loads(_run_isolated(code, tmp_path))
    assert not any(found.values()), found
    code = (
        "import lerobot_egoavflow.conversion as c, lerobot_egoavflow.policies as p\n"
        "from lerobot_egoavflow.configs import config_path\n"
        "urdfs = [config_path(f'robots/{n}.urdf') for n in ('wx250s', 'z1_d435')]\n"
        "print(all(p.is_file() for p in urdfs))\n"
    )
    assert _run_isolated(code, tmp_path) == "True"
