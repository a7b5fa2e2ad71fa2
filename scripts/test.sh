#!/usr/bin/env bash
# The whole test suite, on a fresh machine too: installs what the tests need (a Python venv
# with the iceoryx2 package and scikit-learn, the iox2 command-line tool, Chromium for the
# report), then runs every test.
set -euo pipefail
cd "$(dirname "$0")/.."

# The Python tap test reads a pipeline's stream with the real iceoryx2 package.
if ! .venv/bin/python -c "import iceoryx2" 2>/dev/null; then
  echo "test.sh: creating .venv with iceoryx2 0.10.0" >&2
  python3 -m venv .venv
  .venv/bin/pip install --quiet --disable-pip-version-check iceoryx2==0.10.0
fi
# The network test compares paper mode with scikit-learn's same network on the same data,
# the version its figures were measured with.
if ! .venv/bin/python -c "import sklearn, sys; sys.exit(sklearn.__version__ != '1.9.1')" \
    2>/dev/null; then
  echo "test.sh: installing scikit-learn 1.9.1 into .venv" >&2
  .venv/bin/pip install --quiet --disable-pip-version-check scikit-learn==1.9.1
fi
# The Python package tests run the calflow package (python/), which needs numpy; installed
# again every run (it is pure Python, and pip keeps numpy) so .venv has the tree's version.
.venv/bin/pip install --quiet --disable-pip-version-check ./python
rm -rf python/build python/*.egg-info
export CALFLOW_PYTHON="$PWD/.venv/bin/python"

# The iox2 test lists a running pipeline's services with iceoryx2's own tool.
export PATH="$HOME/.cargo/bin:$PATH"
if ! command -v iox2 >/dev/null 2>&1; then
  echo "test.sh: installing iox2 (iceoryx2-cli 0.10.0)" >&2
  cargo install --quiet --locked iceoryx2-cli --version 0.10.0
fi

# The report test renders the HTML report in headless Chromium and checks the screenshot.
if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1 \
    && ! command -v google-chrome >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "test.sh: installing chromium" >&2
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
  else
    echo "test.sh: WARNING: no chromium and cannot install it (not root or no apt-get):" \
      "report_renders_in_a_browser will be SKIPPED" >&2
  fi
fi

# The TLS tests of tests/hosts.rs make their certificates with openssl.
if ! command -v openssl >/dev/null 2>&1; then
  echo "test.sh: installing openssl" >&2
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq openssl >/dev/null
  else
    echo "test.sh: WARNING: no openssl and cannot install it: the TLS tests will fail" >&2
  fi
fi

# The terminal-view test runs `calflow run` in tmux and reads its screen.
if ! command -v tmux >/dev/null 2>&1; then
  echo "test.sh: installing tmux" >&2
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && apt-get install -y -qq tmux
  else
    sudo apt-get update -qq && sudo apt-get install -y -qq tmux
  fi
fi

# Release: the accuracy and network tests do real numerical work.
cargo test --release "$@"
