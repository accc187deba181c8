//! The Python package's tests (pytest, `python/tests/`), run by `cargo test --workspace`.
//!
//! Cargo builds the extension module (`lib_hvacrl.so`, the cdylib of this crate) before
//! any test runs. This test stages it as `hvacrl/_hvacrl.abi3.so` beside a copy of
//! `python/hvacrl/` under the target directory, the layout `pip install ./python`
//! installs, and runs pytest on it with:
//! - `HVACRL_PYTHON`: a Python that has numpy, gymnasium and pytest; else
//! - a virtual environment at `target/pyenv`, made with `python3 -m venv` and filled from
//!   `python/requirements-test.txt` on first use (it needs PyPI once).
//!
//! The tests that compare with the command line use the `hvacrl` binary beside this test
//! (`target/<profile>/hvacrl`, which `cargo test --workspace` builds). Set
//! `HVACRL_SKIP_PYTHON=1` to skip this test, saying so.

use std::path::{Path, PathBuf};
use std::process::Command;

/// `target/<profile>/deps`, where this test and the cdylib are.
fn deps_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("the test knows its own path");
    exe.parent()
        .expect("the test lives in a directory")
        .to_path_buf()
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("python/ is inside the repository")
        .to_path_buf()
}

fn run(cmd: &mut Command, what: &str) {
    let status = cmd
        .status()
        .unwrap_or_else(|e| panic!("{what}: cannot start {cmd:?}: {e}"));
    assert!(status.success(), "{what} failed ({status}): {cmd:?}");
}

/// The interpreter to test with (see the module doc).
fn python(target: &Path) -> PathBuf {
    if let Some(p) = std::env::var_os("HVACRL_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = target.join("pyenv");
    let py = venv.join("bin").join("python");
    let requirements = repo().join("python").join("requirements-test.txt");
    let wanted = std::fs::read_to_string(&requirements)
        .unwrap_or_else(|e| panic!("reading {}: {e}", requirements.display()));
    let stamp = venv.join("hvacrl-requirements.txt");
    if std::fs::read_to_string(&stamp).ok().as_deref() == Some(wanted.as_str()) && py.exists() {
        return py;
    }
    if !py.exists() {
        run(
            Command::new("python3").arg("-m").arg("venv").arg(&venv),
            "making the test virtual environment (python3 -m venv; or set HVACRL_PYTHON)",
        );
    }
    run(
        Command::new(&py)
            .args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "--disable-pip-version-check",
                "--no-compile",
                "-r",
            ])
            .arg(&requirements),
        "installing the Python test requirements from PyPI (or set HVACRL_PYTHON)",
    );
    std::fs::write(&stamp, wanted).expect("writing the requirements stamp");
    py
}

#[test]
fn python_package_tests_pass() {
    if std::env::var_os("HVACRL_SKIP_PYTHON").is_some_and(|v| v == "1") {
        eprintln!("HVACRL_SKIP_PYTHON=1: the Python package's tests were NOT run");
        return;
    }
    let deps = deps_dir();
    let profile_dir = deps.parent().expect("deps is inside the profile directory");
    let target = profile_dir.parent().expect("the profile is inside target/");
    let lib = deps.join("lib_hvacrl.so");
    assert!(
        lib.exists(),
        "the extension module {} was not built (crate-type cdylib of hvacrl-python)",
        lib.display()
    );

    // Stage the package as pip would install it.
    let stage = profile_dir.join("python-stage");
    let pkg = stage.join("hvacrl");
    let _ = std::fs::remove_dir_all(&stage);
    std::fs::create_dir_all(&pkg).expect("creating the staging directory");
    let src = repo().join("python").join("hvacrl");
    for entry in std::fs::read_dir(&src).expect("reading python/hvacrl") {
        let path = entry.expect("a directory entry").path();
        if path.extension().is_some_and(|e| e == "py") {
            let name = path.file_name().expect("a file name");
            std::fs::copy(&path, pkg.join(name)).expect("copying a module");
        }
    }
    std::fs::copy(&lib, pkg.join("_hvacrl.abi3.so")).expect("copying the extension module");

    let py = python(target);
    let mut cmd = Command::new(&py);
    // From the staging directory: Python puts the working directory first on its path, and
    // from python/ the source package (without this build's module) would shadow the
    // staged one. HVACRL_STAGED makes conftest.py check which one was imported.
    cmd.args(["-m", "pytest", "-q", "-p", "no:cacheprovider"])
        .arg(repo().join("python").join("tests"))
        .current_dir(&stage)
        .env("PYTHONPATH", &stage)
        .env("HVACRL_STAGED", &pkg)
        .env("PYTHONDONTWRITEBYTECODE", "1");
    let cli = profile_dir.join("hvacrl");
    if cli.exists() {
        cmd.env("HVACRL_BIN", &cli).env("HVACRL_REQUIRE_CLI", "1");
    }
    run(&mut cmd, "pytest python/tests");
}
