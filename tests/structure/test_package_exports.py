"""`import focus_rs`: the public names, no torch at import, lazy `focus_rs.train`."""

import subprocess
import sys

import focus_rs


def test_public_names():
    for name in (
        "kci_test",
        "discover_structure",
        "CausalStructure",
        "KCIResult",
        "FocusError",
        "InvalidInputError",
        "InvalidOptionError",
        "TooLargeError",
        "NumericalError",
        "__version__",
    ):
        assert hasattr(focus_rs, name), name
    assert set(focus_rs.__all__) <= set(dir(focus_rs)) | {"train"}


def test_import_does_not_load_torch_and_train_is_lazy():
    code = (
        "import sys, focus_rs\n"
        "assert 'torch' not in sys.modules, 'torch imported by import focus_rs'\n"
        "train = focus_rs.train\n"
        "assert callable(train) and 'torch' in sys.modules\n"
        "import focus_rs.algos\n"
        "assert train is focus_rs.algos.train\n"
        "try:\n"
        "    focus_rs.no_such_attribute\n"
        "except AttributeError as exc:\n"
        "    assert 'no_such_attribute' in str(exc)\n"
        "else:\n"
        "    raise SystemExit('expected AttributeError')\n"
    )
    completed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stderr


def test_car_environment_is_registered_when_focus_rs_envs_is_imported():
    # `import focus_rs` leaves gymnasium alone; `import focus_rs.envs` registers the car.
    code = (
        "import sys, focus_rs\n"
        "assert 'gymnasium' not in sys.modules\n"
        "import focus_rs.envs, gymnasium\n"
        "assert 'focus_rs/CarDriving-v0' in gymnasium.registry\n"
        "gymnasium.make('focus_rs/CarDriving-v0').reset(seed=0)\n"
    )
    completed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stderr
