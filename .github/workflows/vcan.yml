# Runs the whole suite on a hosted runner whose kernel has SocketCAN, with a vcan0 interface, so the
# tests marked `vcan` (which skip on machines without kernel CAN) run for real.
name: tests (with vcan)

on:
  push:
  pull_request:

jobs:
  test:
    runs-on: ubuntu-latest
    timeout-minutes: 60
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Set up vcan0
        run: |
          sudo apt-get update
          sudo apt-get install -y "linux-modules-extra-$(uname -r)" || true
          sudo modprobe vcan
          sudo ip link add dev vcan0 type vcan
          sudo ip link set up vcan0
          ip -details link show vcan0
      - name: vcan tests
        env:
          CI: "true"
          RERUN_ANALYTICS: "0"
        run: |
          python3 -m venv .venv && .venv/bin/pip install -q -e '.[test]'
          .venv/bin/python -m pytest -q -m vcan -rs
      - name: all tests (the README's command)
        env:
          CI: "true"
          RERUN_ANALYTICS: "0"
        run: bash .ci/run
