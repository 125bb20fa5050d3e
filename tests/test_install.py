"""The README's first install command (the main job: ``casog serve``) installs everything the pages use —
the LeRobot / Minari exports and imports and the jobs' TensorBoard event files — with torch pinned; the
extras ``interchange`` and ``tensorboard`` stay for installs of the library alone."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# what the pages reach that the library's core does not need: the module, and the package that brings it
PAGE_PACKAGES = {"pyarrow": "pyarrow", "minari": "minari", "h5py": "minari[hdf5]", "tensorboard": "tensorboard"}


def extras() -> dict[str, list[str]]:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]


def requirements_of(extra_names: list[str]) -> set[str]:
    """The requirements the extras bring, their references to casog's own extras followed."""
    table, seen, out = extras(), set(), set()
    todo = list(extra_names)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        for req in table[name]:
            own = re.fullmatch(r"casog\[([^\]]+)\]", req.replace(" ", ""))
            if own:
                todo.extend(own.group(1).split(","))
            else:
                out.add(req)
    return out


def first_install_command() -> str:
    readme = (REPO / "README.md").read_text()
    block = re.search(r"\*\*Set up and run the main job\*\*.*?```\n(.*?)\n```", readme, re.S)
    assert block, "the README's main-job block"
    return block.group(1)


def test_the_main_job_install_brings_what_the_pages_use() -> None:
    cmd = first_install_command()
    assert "-c constraints.txt" in cmd and "casog serve" in cmd, cmd
    chosen = re.search(r"-e '\.\[([^\]]+)\]'", cmd).group(1).split(",")
    reqs = requirements_of(chosen)
    names = {re.split(r"[<>=!~;\s]", r, maxsplit=1)[0] for r in reqs}
    for module, package in PAGE_PACKAGES.items():
        assert any(r.startswith(package) for r in reqs) or package in names, (module, sorted(reqs))
    assert {"fastapi", "uvicorn", "sqlalchemy"} <= names


def test_the_library_extras_stay() -> None:
    table = extras()
    assert any(r.startswith("pyarrow") for r in table["interchange"])
    assert any(r.startswith("tensorboard") for r in table["tensorboard"])
    assert not any(r.startswith("casog") for r in table["interchange"] + table["tensorboard"])


def test_torch_stays_pinned() -> None:
    pins = (REPO / "constraints.txt").read_text().splitlines()
    assert "torch==2.13.0" in pins


def test_the_main_job_install_brings_the_object_store_client_and_dev_the_s3_server() -> None:
    """``CASOG_STORAGE_URL=s3://…`` works after the README's install (obstore, the ``storage`` extra, which
    ``server`` brings), and the tests' S3 server comes with ``dev``; both pinned."""
    chosen = re.search(r"-e '\.\[([^\]]+)\]'", first_install_command()).group(1).split(",")
    assert any(r.startswith("obstore") for r in requirements_of(chosen))
    assert any(r.startswith("moto[server]") for r in extras()["dev"])
    pins = (REPO / "constraints.txt").read_text().splitlines()
    assert any(p.startswith("obstore==") for p in pins) and any(p.startswith("moto==") for p in pins)
