"""
Where the tests live: a reader finds the tests of a module by its name.

The tests of lie_registration/<room>/<module>.py are in
test/<room>/test_<module>.py, or in test/<room>/test_<module>_<topic>.py
where one file would pass 400 lines.  Tests of the project as a whole
are in test/project/, named after a top-level module
(lie_registration/errors.py) or listed in CROSS_CUTTING below.
"""

import pathlib

TESTS = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = TESTS.parent / "lie_registration"
# Tests of no single module, each with what it covers.
CROSS_CUTTING = {
    "flake8",         # code style of the package, tests, examples, benchmarks
    "pep257",         # docstring style of the same
    "layout",         # rooms, import directions, module sizes, test names
    "public_api",     # every documented form of every public argument
    "hostile_input",  # bad input through the command line and the estimator
    "kernel_twins",   # every compiled kernel of every room against its twin
    "packaging",      # the colcon build and the installed node
    "package_xml",    # package.xml's run dependencies and rosdep keys
    "quickstart",     # examples/quickstart.py, the README's Python quick start
    "shared_data",    # the real scans in /work/shared/data are where expected
    "ros_env",        # tools/ros_env.sh, the DDS safety wrapper
    "harness",        # benchmarks/harness.py, the benchmarks' shared code
}


def _covers(name: str, subjects) -> bool:
    """Tell whether test_<name>.py is named after a subject (+ _<topic>)."""
    return any(name == s or name.startswith(s + "_") for s in subjects)


def _modules(folder: pathlib.Path):
    return {p.stem for p in folder.glob("*.py") if p.stem != "__init__"}


def test_every_test_file_names_the_module_it_tests():
    rooms = {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").exists()}
    wrong = []
    for path in sorted(TESTS.rglob("test_*.py")):
        rel = path.relative_to(TESTS)
        name = path.stem[len("test_"):]
        if len(rel.parts) != 2:
            wrong.append(f"{rel}: not in test/<room>/ or test/project/")
        elif rel.parts[0] == "project":
            if not _covers(name, CROSS_CUTTING | _modules(PACKAGE)):
                wrong.append(f"{rel}: no top-level module {name}.py and "
                             "not in CROSS_CUTTING")
        elif rel.parts[0] not in rooms:
            wrong.append(f"{rel}: no room lie_registration/{rel.parts[0]}/")
        elif not _covers(name, _modules(PACKAGE / rel.parts[0])):
            wrong.append(f"{rel}: no module lie_registration/{rel.parts[0]}/"
                         f"{name}.py (nor a prefix of it)")
    assert not wrong, "\n".join(wrong)


def test_cross_cutting_names_are_in_use():
    used = {p.stem[len("test_"):] for p in (TESTS / "project").glob("test_*.py")}
    unused = {c for c in CROSS_CUTTING
              if not any(_covers(n, {c}) for n in used)}
    assert not unused, f"CROSS_CUTTING names no test file: {sorted(unused)}"


def test_every_test_folder_is_a_package():
    """Same basenames in two rooms (test_odometry.py) need distinct modules."""
    missing = [str(d.relative_to(TESTS)) for d in TESTS.iterdir()
               if d.is_dir() and list(d.glob("test_*.py"))
               and not (d / "__init__.py").exists()]
    assert not missing, f"test folders without __init__.py: {missing}"
    assert not (TESTS / "__init__.py").exists(), \
        "test/ itself must stay no package: 'test' is the standard library's"
