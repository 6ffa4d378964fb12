"""Set up the ROS 2 environment: a virtual environment with the ROS 2 Jazzy wheels, colcon and this package
(the ``ros2`` extra), and ``transfusion_msgs`` built in it by ``colcon build`` from ``edge/messages``.

    python3 -m edge.ros2.setup [--venv .venv-ros2]

The wheels get an environment of their own: ``ros-wheels-bootstrapper`` (a dependency of ``ros-rclpy``)
re-executes every Python process started from its environment to set ``LD_LIBRARY_PATH``, which the
predictor's environment should not inherit. The wheels were built in a manylinux container, and the CMake
files they export name that container's Python headers and numpy; :func:`localise_cmake_exports` rewrites
those two paths to this environment's before colcon runs. The built package lies in
``<venv>/transfusion_msgs/install``; :func:`messages_env` gives the environment that imports it.
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import os
import re
import subprocess
import sys
import venv
from pathlib import Path

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[2]
MESSAGES = Path(__file__).resolve().parents[1] / "messages"
DEFAULT_VENV = Path(".venv-ros2")
WORKSPACE = "transfusion_msgs"  # the colcon workspace inside the environment
# the Python prefix of the container the wheels were built in, as their exported CMake files name it
FOREIGN_PYTHON = re.compile(r"/opt/python/cp3\d+-cp3\d+(?P<rest>/include/python3\.\d+|/lib/python3\.\d+/site-packages)")


class SetupError(RuntimeError):
    """A step of the setup that failed, with what to do about it."""


def venv_python(env: Path) -> Path:
    return env / "bin" / "python"


def _run(cmd: list[str], **kw) -> None:
    log.info("%s", " ".join(str(c) for c in cmd))
    done = subprocess.run([str(c) for c in cmd], check=False, **kw)
    if done.returncode != 0:
        raise SetupError(f"{' '.join(str(c) for c in cmd[:3])} ... exited with {done.returncode}")


def _query(python: Path, code: str) -> str:
    # -S would skip the bootstrapper's re-exec too, but then site-packages is missing: the env guard does it
    env = dict(os.environ, _ROS_WHEELS_BOOTSTRAP_COMPLETE="1")
    return subprocess.run([str(python), "-c", code], check=True, capture_output=True, text=True, env=env).stdout.strip()


def install(env: Path, source: Path = REPO) -> None:
    """Create ``env`` (if needed) and install this package with its ``ros2`` extra into it."""
    if not venv_python(env).exists():
        log.info("creating %s", env)
        venv.EnvBuilder(with_pip=True).create(env)
    _run([venv_python(env), "-m", "pip", "install", "--quiet", "-e", f"{source}[ros2]"])


def localise_cmake_exports(env: Path) -> int:
    """Rewrite the wheels' build-container Python paths in ``env/share/**/*.cmake`` to this environment's;
    returns the number of files changed (0 when already done)."""
    python = venv_python(env)
    include = _query(python, "import sysconfig; print(sysconfig.get_paths()['include'])")
    site = _query(python, "import sysconfig; print(sysconfig.get_paths()['purelib'])")
    if not (Path(include) / "Python.h").exists():
        raise SetupError(f"{include}/Python.h is missing: colcon builds C extensions against this Python; "
                         "install its headers (Debian: python3-dev)")
    changed = 0
    for path in (env / "share").rglob("*.cmake"):
        text = path.read_text()
        new = FOREIGN_PYTHON.sub(lambda m: include if "/include/" in m["rest"] else site, text)
        if new != text:
            path.write_text(new)
            changed += 1
    return changed


def sources_digest(messages: Path = MESSAGES) -> str:
    """SHA-256 over the package's interface files: what a build was made from."""
    h = hashlib.sha256()
    for path in sorted([messages / "package.xml", messages / "CMakeLists.txt", *messages.glob("msg/*.msg")]):
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def build_messages(env: Path, messages: Path = MESSAGES) -> Path:
    """``colcon build`` the interface package into ``env/transfusion_msgs``; returns its install folder."""
    env = env.resolve()
    ws = env / WORKSPACE
    tools = dict(os.environ, AMENT_PREFIX_PATH=str(env), CMAKE_PREFIX_PATH=str(env),
                 PATH=f"{env / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}")
    _run([env / "bin" / "colcon", "--log-base", ws / "log", "build", "--base-paths", messages,
          "--build-base", ws / "build", "--install-base", ws / "install", "--event-handlers", "console_direct-",
          "--cmake-args", f"-DPython3_EXECUTABLE={venv_python(env)}", "-DBUILD_TESTING=OFF"], env=tools)
    (ws / "install" / "sources.sha256").write_text(sources_digest(messages) + "\n")
    return ws / "install"


def messages_env(env: Path, base: dict | None = None) -> dict:
    """The process environment in which ``env``'s Python imports the built ``transfusion_msgs``."""
    env = env.resolve()
    prefix = env / WORKSPACE / "install" / "transfusion_msgs"
    site = next((prefix / "lib").glob("python3.*/site-packages"), None)
    if site is None:
        raise SetupError(f"{prefix} holds no built package: run python3 -m edge.ros2.setup --venv {env}")
    out = dict(os.environ if base is None else base)

    def prepend(key: str, value: Path) -> None:
        out[key] = os.pathsep.join([str(value), *[p for p in out.get(key, "").split(os.pathsep) if p]])

    prepend("AMENT_PREFIX_PATH", prefix)
    prepend("LD_LIBRARY_PATH", prefix / "lib")
    prepend("PYTHONPATH", site)
    out.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)  # the wheels' bootstrapper adds its own libraries again
    return out


def built_digest(env: Path) -> str | None:
    path = env / WORKSPACE / "install" / "sources.sha256"
    return path.read_text().strip() if path.exists() else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python3 -m edge.ros2.setup", description=__doc__.split("\n\n")[0])
    p.add_argument("--venv", type=Path, default=DEFAULT_VENV, help="the environment to create or update (%(default)s)")
    p.add_argument("--skip-install", action="store_true", help="only rebuild the messages in an existing environment")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        if not args.skip_install:
            install(args.venv)
        n = localise_cmake_exports(args.venv)
        log.info("%d exported CMake files of the wheels now name this environment's Python", n)
        out = build_messages(args.venv)
    except (SetupError, subprocess.CalledProcessError) as exc:
        log.error("ROS 2 setup failed: %s", exc)
        return 1
    log.info("transfusion_msgs built in %s; the node: %s/bin/edge-ros2 --config CELL.yaml", out, args.venv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
