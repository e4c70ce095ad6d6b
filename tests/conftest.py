"""Fixtures shared by every area's tests, and the run-wide rules.

The README's test command (``make test``, scripts/run_tests.sh) runs the
suite over four processes with pytest-xdist (``-n 4 --dist loadgroup``); a
plain ``pytest`` runs it in one.  Both must pass, so a test has to be written
for either.  Written the ordinary way, it is:

- **Files**: use ``tmp_path`` / ``tmp_path_factory`` (each worker has its own
  base folder).  Never write into the checkout or a fixed path under /tmp; a
  folder outside pytest's (e.g. PostgreSQL's data dir) comes from
  ``tempfile.mkdtemp``.
- **Ports**: ``tests.helpers.free_port()`` or ``--port 0``; never a fixed port
  (only test_readme.py runs the README's fixed-port lines, 8000 and 5077;
  nothing else may listen on them).
- **PostgreSQL**: the ``postgres_url`` fixture (tests/study_app/conftest.py)
  gives a new, empty database on a server the session starts; under xdist each
  worker starts its own server (own data dir, own free port).  Never use a
  fixed database name.
- **Derived-data cache** (``CARISTUDY_CACHE``): shared by the workers, as by
  two commands of one user; every entry is built under a lock
  (``caristudy_common.cache.build_lock``) and written atomically, so workers
  missing the same entry build it once.  A test that needs a cold cache sets
  ``CARISTUDY_CACHE`` to a folder under its ``tmp_path``.
- **Order**: a test may rely on an earlier test *of its own module* (module
  fixtures, a second run reusing the first's output): every module that has
  a module- or class-scoped fixture runs whole, in file order, on one worker
  (an ``xdist_group`` per module, added here).  Across modules no order
  holds: never rely on another module having run, nor on a cache being warm.
- **Processes**: every process a test starts, it ends, also on failure.  The
  run carries a mark in its environment (``CARISTUDY_TEST_RUN``) and, after
  the session and its workers have ended, any process still carrying it fails
  the run (see tests/test_zz_no_orphans.py).
- Session fixtures (the Playwright driver, chromium, PostgreSQL, the study
  app's stimulus set) are per worker: they are built once in each worker.
"""
import os
import uuid
from pathlib import Path

import pytest

from tests.helpers import CHROMIUM, CHROMIUM_ARGS, RUN_MARK, left_running

# the run's mark, set when this file is imported: in the main pytest process
# before it starts any worker (which inherits it), and before any test
RUN_ID = os.environ.setdefault(RUN_MARK, uuid.uuid4().hex)


def _is_worker(config) -> bool:
    return hasattr(config, "workerinput")


# -------------------------------------------------------------- scheduling
#: modules run first under xdist (the long poles of a cold run, longest first),
#: so that the workers end together; others follow in collection order
LONG_POLES = ("tests/caristudy/test_readme.py", "tests/study_app/test_browser.py",
              "tests/caristudy/test_demo.py", "tests/caristudy/test_own_study.py",
              "tests/stimuli/test_reproducible.py")


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Under xdist: one ``xdist_group`` per module that has module- or
    class-scoped fixtures (it runs whole, in order, on one worker, and builds
    its fixtures once), and the long poles first.  A serial run is untouched."""
    if not _is_worker(config):
        return
    by_module = {}
    for item in items:
        by_module.setdefault(item.nodeid.split("::")[0], []).append(item)
    for module, its in by_module.items():
        scoped = any(fd.scope in ("module", "class") and fd.baseid.split("::")[0] == module
                     for it in its for defs in getattr(it, "_fixtureinfo").name2fixturedefs.values()
                     for fd in defs)
        if scoped:
            for it in its:
                it.add_marker(pytest.mark.xdist_group(module))

    def rank(item):
        module = item.nodeid.split("::")[0]
        return LONG_POLES.index(module) if module in LONG_POLES else len(LONG_POLES)

    items.sort(key=rank)  # stable: each module keeps its own order


# ------------------------------------------------------------ no orphans
@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session, exitstatus):
    """In the main pytest process, after every test, fixture and worker has
    ended: a process that still carries this run's mark was left behind by a
    test; name it and fail the run."""
    if _is_worker(session.config):
        return
    left = left_running(os.environ[RUN_MARK])
    if not left:
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    lines = [f"  {pid}: {cmd}" for pid, cmd in left]
    message = "processes started by the tests are still running:\n" + "\n".join(lines)
    if reporter is not None:
        reporter.write_sep("=", "processes left running", red=True)
        reporter.write_line(message)
    else:
        print(message)
    session.exitstatus = pytest.ExitCode.TESTS_FAILED


# ---------------------------------------------------------------- fixtures
@pytest.fixture(scope="session")
def playwright_instance():
    """One Playwright driver for the whole run: its sync API cannot be started
    twice while a first instance is alive, so every browser test launches its
    chromium from this one."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="needs the playwright package")
    with sync_api.sync_playwright() as pw:
        yield pw


@pytest.fixture(scope="session")
def chromium(playwright_instance):
    """Debian's chromium, headless, launched once for the run (no browser download)."""
    if not Path(CHROMIUM).exists():
        pytest.skip(f"needs {CHROMIUM} (Debian's chromium package)")
    browser = playwright_instance.chromium.launch(executable_path=CHROMIUM, headless=True,
                                                  args=CHROMIUM_ARGS)
    yield browser
    browser.close()
