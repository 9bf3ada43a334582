"""Packaging: what ``import tpsn_jax`` touches, the CPU flag MJX needs, the install extras.

Each import check runs in a fresh interpreter (a subprocess), since this process
has imported everything already.
"""

import importlib.metadata
import os
import pathlib
import re
import subprocess
import sys
import tomllib

import pytest

ROOT = pathlib.Path(__file__).parent.parent
FLAG = "--xla_cpu_use_fusion_emitters=false"


def _jaxlib_needs_flag():
    # independent of tpsn_jax.sim._xla_flags: the flag exists and is needed on jaxlib 0.7.1 - 0.11.0
    version = tuple(int(re.match(r"\d+", p).group()) for p in
                    importlib.metadata.version("jaxlib").split(".")[:3])
    return (0, 7, 1) <= version <= (0, 11, 0)


def _python(code, **env):
    full = {k: v for k, v in os.environ.items()
            if k not in ("XLA_FLAGS", "TPSN_JAX_NO_XLA_FLAG")}
    full.update({k: v for k, v in env.items() if v is not None})
    full["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=full, cwd=ROOT, timeout=200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout.strip().splitlines()[-1]


REPORT = """
import json, os, sys
{body}
from jax._src import xla_bridge
print(json.dumps(dict(flags=os.environ.get("XLA_FLAGS"), started=xla_bridge.backends_are_initialized(),
                      loaded=sorted(m for m in ("mujoco", "mujoco.mjx", "matplotlib") if m in sys.modules))))
"""


@pytest.mark.parametrize("flags", [None, "--xla_cpu_enable_fast_math=false"])
def test_import_tpsn_jax_leaves_xla_flags_and_imports_no_mujoco_or_matplotlib(flags):
    import json

    body = "import tpsn_jax, tpsn_jax.clouds, tpsn_jax.datasets, tpsn_jax.plot, tpsn_jax.cli"
    out = json.loads(_python(REPORT.format(body=body), XLA_FLAGS=flags))
    assert out == dict(flags=flags, started=False, loaded=[])


def test_import_tpsn_jax_sim_adds_the_flag_before_jax_starts():
    import json

    body = "import tpsn_jax, tpsn_jax.sim"
    out = json.loads(_python(REPORT.format(body=body), XLA_FLAGS="--xla_cpu_enable_fast_math=false"))
    expected = "--xla_cpu_enable_fast_math=false" + (" " + FLAG if _jaxlib_needs_flag() else "")
    assert out == dict(flags=expected, started=False, loaded=[])
    # opting out, or a value of the user's own, leaves XLA_FLAGS as it is
    out = json.loads(_python(REPORT.format(body=body), TPSN_JAX_NO_XLA_FLAG="1"))
    assert out["flags"] is None
    mine = "--xla_cpu_use_fusion_emitters=true"
    assert json.loads(_python(REPORT.format(body=body), XLA_FLAGS=mine))["flags"] == mine


WARN = """
import warnings
{before}
from tpsn_jax.sim import insertion
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    insertion.build_model()
    insertion.build_model()
texts = [str(w.message) for w in caught if "XLA_FLAGS" in str(w.message)]
print(repr(texts))
"""


@pytest.mark.parametrize("order", ["jax first", "tpsn_jax.sim first", "opted out"])
def test_mjx_on_a_cpu_backend_started_without_the_flag_warns_once(order):
    import ast

    before = ("import jax.numpy as jnp; jnp.ones(3).block_until_ready()" if order != "tpsn_jax.sim first"
              else "import tpsn_jax.sim; import jax.numpy as jnp; jnp.ones(3).block_until_ready()")
    env = dict(TPSN_JAX_NO_XLA_FLAG="1") if order == "opted out" else {}
    texts = ast.literal_eval(_python(WARN.format(before=before), **env))
    if order == "jax first" and _jaxlib_needs_flag():
        assert len(texts) == 1, texts
        assert f"XLA_FLAGS={FLAG}" in texts[0] and "import tpsn_jax.sim before" in texts[0]
    else:
        assert texts == []


CLI = """
import sys
for name in {blocked!r}:
    sys.modules[name] = None          # as if the optional dependency were not installed
from tpsn_jax.cli import main
sys.exit(main({argv!r}))
"""


@pytest.mark.parametrize("blocked, argv, extra", [
    (["mujoco"], ["insertion", "--toy"], "sim"),
    (["matplotlib"], ["erase", "--toy"], "sim"),
    (["matplotlib"], ["toy2d"], "plot"),
    (["matplotlib"], ["register", "assets/sample_source.ply", "assets/sample_target.obj",
                      "--plot", "w.png"], "plot"),
])
def test_cli_names_the_missing_extra_in_one_line(tmp_path, blocked, argv, extra):
    out_flag = ["--out", str(tmp_path / ("out" if extra == "sim" else "out.npz"))]
    if argv[0] == "toy2d":
        out_flag = ["--out", str(tmp_path / "toy.png")]
    argv = [str(ROOT / a) if a.startswith("assets/") else a for a in argv]
    argv = [str(tmp_path / a) if a == "w.png" else a for a in argv]
    env = {k: v for k, v in os.environ.items()}
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run([sys.executable, "-c", CLI.format(blocked=blocked, argv=argv + out_flag)],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=200)
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert f"'{extra}'" in lines[0] and f'pip install -e ".[{extra}]"' in lines[0], lines[0]
    assert blocked[0] in lines[0]
    assert list(tmp_path.iterdir()) == []  # nothing written


def _requirements(specs):
    return {re.split(r"[\[<>=!~; ]", s, maxsplit=1)[0].lower(): s for s in specs}


def test_pyproject_ranges_and_extras():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = _requirements(project["dependencies"])
    extras = {k: _requirements(v) for k, v in project["optional-dependencies"].items()}
    assert set(core) == {"jax", "jaxlib", "optax", "numpy", "trimesh", "tqdm"}
    for spec in project["dependencies"] + project["optional-dependencies"]["sim"]:
        assert "==" not in spec and ">=" in spec, spec  # ranges with a lowest version, no pins
    for name in ("jax", "jaxlib"):
        assert "!=0.10.*" in core[name]  # 0.10.2 deadlocked on CPU
    sim = extras["sim"]
    assert {"mujoco", "mujoco-mjx", "matplotlib"} <= set(sim)
    assert sim["mujoco"].split("mujoco")[1] == sim["mujoco-mjx"].split("mujoco-mjx")[1]  # lockstep
    assert "matplotlib" in extras["plot"] and "jax" in extras["cuda"]
    assert "tpsn_jax" in extras["test"] and "sim" in extras["test"]["tpsn_jax"]


def test_readme_quick_start_is_two_commands_and_ci_runs_its_test_command():
    readme = (ROOT / "README.md").read_text()
    quick = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    commands = re.findall(r"```bash\n(.*?)\n```", quick, re.S)
    assert commands == ['pip install -e ".[sim]" && tpsn-jax insertion --quick',
                        'pip install -e ".[test]" && pytest']
    assert commands[1] in (ROOT / ".ci" / "run").read_text()
