# cedm: `make run` and `make test` do all set-up they need on a fresh machine.
SHELL := /bin/bash
.DEFAULT_GOAL := help
PY := .venv/bin/python
CARGO ?= cargo
GOLDEN := target/golden
# golden kinds: arch env [options]
GOLDEN_KINDS := "dt --env hopper" "cedt --env hopper" "dt --env halfcheetah" "cedt --env walker2d" \
                "cedt --env hopper --hist-mode normalized" "dc --env hopper" "cedc --env walker2d" \
                "dmamba --env hopper" "cedmamba --env halfcheetah"

# MuJoCo 2.2.2, the second physics backend (issue #18, docs/physics-versions.md): `make setup
# MUJOCO22=1` installs Debian's packages; every build and test turns the mujoco22 feature on where
# 2.2.2's headers are (MUJOCO22=0 turns it off), so that CI, without them, builds as before
MUJOCO22_HEADER := /usr/include/mujoco/mujoco.h
MUJOCO22 ?= $(if $(wildcard $(MUJOCO22_HEADER)),1,0)
comma := ,
# for cargo invocations of the workspace, and of cedm-deploy alone
FEATURES := $(if $(filter 1,$(MUJOCO22)),--features cedm-deploy/mujoco22$(comma)cedm-tests/mujoco22,)
DEPLOY_FEATURES := $(if $(filter 1,$(MUJOCO22)),--features mujoco22,)

.PHONY: help setup setup-mujoco build golden nostd test test-all test-rust test-py capi cross setup-cross test-aarch64 test-aarch64-golden test-aarch64-e2e run data zoo bench bench-sim bench-peers bench-train study study-save study-report study-tiny physics-versions lint fmt clean fuzz soak

help:
	@echo "make run         - set up MuJoCo (no venv), build, evaluate the bundled Hopper CEDT and DT (Figure 2 in target/)"
	@echo "make test        - set up, then every test: test-rust, nostd, test-py, capi, test-aarch64(-golden, -e2e)"
	@echo "                   (the MuJoCo 2.2.2 ones where its headers are; its last line says whether they ran)"
	@echo "make setup       - the Python venv (.venv, PyTorch) and the MuJoCo 3.17.0 library (idempotent);"
	@echo "                   MUJOCO22=1 also installs MuJoCo 2.2.2 (Debian's libmujoco2.2.2, for --mujoco 2.2)"
	@echo "make setup-mujoco - the MuJoCo 3.17.0 library alone, from the mujoco wheel (what build and run need)"
	@echo "make build       - cargo build --release of the workspace (sets up the MuJoCo library, no venv)"
	@echo "make golden      - golden files for the parity tests into target/golden (remade when the exporter changes)"
	@echo "make test-rust   - cargo test of the workspace (needs golden)"
	@echo "make nostd       - build the no_std check crate and run its C driver"
	@echo "make test-py     - the exporter's pytest suite against the release cedm binary"
	@echo "make capi        - the C ABI: examples/c/replay.c against libcedm.so and libcedm.a"
	@echo "make cross       - aarch64 (Raspberry Pi, Jetson): cedm, libcedm.{so,a} and the no_std staticlib in"
	@echo "                   target/cross/aarch64-unknown-linux-gnu/release (sets up the toolchain with apt)"
	@echo "make test-aarch64 - models' and runtime's aarch64 unit tests under qemu on three emulated CPUs (QEMU_CPUS)"
	@echo "make test-aarch64-golden - the tests crate (golden parity, streaming, allocations, bf16) under qemu -cpu max, 22 steps"
	@echo "make test-aarch64-e2e - aarch64 under qemu: no_std driver, C example, a rollout against x86's"
	@echo "make bench       - criterion benches (step latency)"
	@echo "make bench-sim   - cedm-sim against Gymnasium, env steps per second"
	@echo "make bench-peers - cedm bench vs PyTorch, TorchScript and ONNX Runtime on one core (CORE=1)"
	@echo "make bench-train - seconds per training step, train's CPU kernels vs a plain eager loop (CORE=1)"
	@echo "make fuzz        - bounded fuzz run of the loaders and binning (FUZZ_CASES=N, default 20000)"
	@echo "make soak        - a policy stepped 1M times: memory and latency over time (STEPS=N, POLICY=FILE)"
	@echo "make data        - D4RL-style datasets for every env and level (slow; TRANSITIONS=N, THREADS=N)"
	@echo "make zoo         - retrain the bundled policies from make data (hours on CPU), remake their cards"
	@echo "make study       - the study's grid on Ray (GRID=study/grid.toml, CORE=1, STUDY_LANES=1; resumable), then study-report"
	@echo "make study-save  - the unfinished trials' checkpoints into study/checkpoints/ (commit them)"
	@echo "make study-report - docs/results.md from the committed study/results (tables at STUDY_AT=30000 steps)"
	@echo "make physics-versions - docs/physics-versions.md: MuJoCo 2.2.2 against 3.17 (needs make setup MUJOCO22=1)"
	@echo "make study-tiny  - the sweep end to end on a two-trial grid of 4 steps (into target/study-tiny)"
	@echo "make lint        - cargo fmt --check, clippy -D warnings (workspace and nostd-check), ruff check and ruff format --check"
	@echo "make fmt         - cargo fmt (workspace and nostd-check) and ruff format"
	@echo "make clean       - cargo clean, and nostd-check's target"

setup:
	@scripts/setup.sh
	@if [ "$(MUJOCO22)" = 1 ]; then scripts/setup_mujoco22.sh; fi

# the Rust build needs only the MuJoCo library: the wheel alone (scripts/setup_mujoco.sh), no venv
MUJOCO_LIB := .mujoco-installed-by-make-setup/lib/libmujoco.so.3.17.0
$(MUJOCO_LIB):
	@scripts/setup_mujoco.sh

setup-mujoco: $(MUJOCO_LIB)

build: $(MUJOCO_LIB)
	$(CARGO) build --release --workspace $(FEATURES)

# targets that run .venv's python after `build` (which no longer makes the venv) name it here
data zoo bench-sim bench-peers study study-tiny: .venv/.cedm-setup

# remade when the exporter or the venv changes (not on every run: `setup` is phony)
$(GOLDEN)/.stamp: .venv/.cedm-setup $(wildcard exporter/cedm_export/*.py)
	@mkdir -p $(GOLDEN)
	@for k in $(GOLDEN_KINDS); do $(PY) -m cedm_export golden --arch $$k --out $(GOLDEN) --seed 3 --force || exit 1; done
	@$(PY) -W ignore::DeprecationWarning -m cedm_export simref --out $(GOLDEN) --force
	@touch $@

.venv/.cedm-setup: exporter/requirements.txt exporter/pyproject.toml
	@scripts/setup.sh

golden: setup $(GOLDEN)/.stamp

nostd: golden
	cd nostd-check && $(CARGO) build --release
	cc -O2 -o nostd-check/target/driver nostd-check/driver.c nostd-check/target/release/libcedm_nostd_check.a
	nostd-check/target/driver

test-rust: golden
	$(CARGO) test --workspace $(FEATURES)

test-py: golden
	$(CARGO) build --release -p cedm-deploy $(DEPLOY_FEATURES)
	CEDM_BIN=$(CURDIR)/target/release/cedm $(PY) -m pytest -q exporter/tests

# the C ABI (capi/, header capi/include/cedm.h written by its build): examples/c/replay.c linked
# against libcedm.so and libcedm.a must print exactly the actions of `cedm replay --feed recorded`
CAPI_OUT := target/capi
CAPI_CFLAGS := -std=c11 -O2 -Wall -Wextra -Werror -Icapi/include
capi: setup
	$(CARGO) build --release -p cedm-deploy $(DEPLOY_FEATURES)
	$(CARGO) build --release -p cedm-capi
	@mkdir -p $(CAPI_OUT)
	$(CC) $(CAPI_CFLAGS) -o $(CAPI_OUT)/replay examples/c/replay.c -Ltarget/release -lcedm -Wl,-rpath,'$$ORIGIN/../release'
	$(CC) $(CAPI_CFLAGS) -o $(CAPI_OUT)/replay-static examples/c/replay.c target/release/libcedm.a -lgcc_s -lutil -lrt -lpthread -lm -ldl -lc
	$(PY) examples/c/compare_replay.py --cedm target/release/cedm --policy zoo/dt-hopper-demo.f16.safetensors \
	    --trajectory zoo/hopper-demo.trajectory.safetensors $(CAPI_OUT)/replay $(CAPI_OUT)/replay-static

# aarch64 (issue #30, README "On a Raspberry Pi or a Jetson"): cross-built with Debian's rustc-web
# and its aarch64 std (scripts/setup_cross.sh; rustup's toolchain has only the x86-64 std), linked
# against the aarch64 libmujoco.so.3.17.0 of the mujoco wheel, run under qemu-aarch64-static. Its
# own target folder: another compiler, nothing of the x86 build can be shared. RUSTFLAGS replaces
# .cargo/config.toml's rpath (the x86 library) by the aarch64 one's.
CROSS_TARGET := aarch64-unknown-linux-gnu
CROSS_DIR := target/cross
CROSS_OUT := $(CROSS_DIR)/$(CROSS_TARGET)
MUJOCO_AARCH64 := .mujoco-aarch64/lib
CROSS_ENV := RUSTC=/usr/bin/rustc CARGO_TARGET_DIR=$(CURDIR)/$(CROSS_DIR) \
    CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc \
    MUJOCO_DYNAMIC_LINK_DIR=$(CURDIR)/$(MUJOCO_AARCH64) \
    RUSTFLAGS='-C link-args=-Wl,-rpath,$$ORIGIN/../../../../$(MUJOCO_AARCH64):$$ORIGIN/../../../../../$(MUJOCO_AARCH64)'
CROSS_CARGO := $(CROSS_ENV) /usr/bin/cargo
XCC := aarch64-linux-gnu-gcc
# qemu: never with -L (it hangs on threads), and SIGKILL, as a hung qemu ignores SIGTERM
QEMU := timeout -s KILL 1800 qemu-aarch64-static
# max: NEON and bf16 (NeonBf16 runs); cortex-a76 (Raspberry Pi 5) and cortex-a53 (Pi 3): NEON alone
QEMU_CPUS ?= max cortex-a76 cortex-a53
CROSS_TESTS := --no-default-features --test parity --test streaming --test alloc --test bf16_products

$(MUJOCO_AARCH64)/libmujoco.so.3.17.0 /usr/bin/qemu-aarch64-static /usr/lib/rustlib/$(CROSS_TARGET):
	@scripts/setup_cross.sh

setup-cross: $(MUJOCO_AARCH64)/libmujoco.so.3.17.0 /usr/bin/qemu-aarch64-static /usr/lib/rustlib/$(CROSS_TARGET)

cross: setup-cross
	$(CROSS_CARGO) build --release --target $(CROSS_TARGET) -p cedm-deploy -p cedm-capi
	cd nostd-check && $(CROSS_CARGO) build --release --target $(CROSS_TARGET)
	$(XCC) -O2 -o $(CROSS_OUT)/release/nostd-driver nostd-check/driver.c $(CROSS_OUT)/release/libcedm_nostd_check.a
	@file $(CROSS_OUT)/release/cedm $(CROSS_OUT)/release/libcedm.so $(CROSS_OUT)/release/nostd-driver \
	    | sed 's/, BuildID.*//'
	@# `file` calls an archive only "ar archive": the machine of every object in it, from its ELF header
	@for a in libcedm.a libcedm_nostd_check.a; do \
	    m=$$(aarch64-linux-gnu-readelf -h $(CROSS_OUT)/release/$$a | sed -n 's/^ *Machine: *//p' | sort -u | paste -sd,); \
	    echo "$(CROSS_OUT)/release/$$a: ar archive, objects for $$m"; \
	    [ "$$m" = AArch64 ] || { echo "cross: $$a holds objects for $$m, not only AArch64" >&2; exit 1; }; done

# in the test profile (faster to build than release): models' and runtime's unit tests (every
# kernel against its plain twin on every path the emulated CPU reports) under each of QEMU_CPUS,
# then (in `make test`) test-aarch64-golden.
test-aarch64: setup-cross
	$(CROSS_CARGO) test --target $(CROSS_TARGET) --no-run -p cedm-models -p cedm-runtime --lib
	@for cpu in $(QEMU_CPUS); do echo "test-aarch64: qemu -cpu $$cpu"; \
	    export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="$(QEMU) -cpu $$cpu"; \
	    $(CROSS_CARGO) test -q --target $(CROSS_TARGET) -p cedm-models -p cedm-runtime --lib || exit 1; done

# the tests crate on the aarch64 build (without its MuJoCo tests): golden parity for all kinds,
# streaming equals window, zero allocations per step, the bf16 products (neon-bf16), under
# `-cpu max` only, as every one of QEMU_CPUS picks the same default path (neon; the unit tests
# above run each CPU's branches). qemu emulates every float operation (about 90x the host), so
# the episodes are cut to QEMU_TEST_STEPS (the padded start, the rings' first wrap at K = 20 and
# a step past it), the half-precision tests run one stem a family (QEMU_HALF_STEMS), and the two
# tests that hold the fast step to the literal padded forward (the unit tests hold each kernel
# to its twin) are left to the x86 run. docs/aarch64.md has the times.
QEMU_TEST_STEPS ?= 22
QEMU_HALF_STEMS ?= dt_hopper,cedc_walker2d,cedmamba_halfcheetah
QEMU_SKIP := --skip fast_step_equals_reference_forward --skip dt_stream_equals_the_literal_reference_forward
test-aarch64-golden: setup-cross golden
	$(CROSS_CARGO) test --target $(CROSS_TARGET) --no-run -p cedm-tests $(CROSS_TESTS)
	@echo "test-aarch64-golden: qemu -cpu max, $(QEMU_TEST_STEPS) steps an episode"
	CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="$(QEMU) -cpu max" CEDM_TEST_STEPS=$(QEMU_TEST_STEPS) \
	    CEDM_HALF_STEMS=$(QEMU_HALF_STEMS) $(CROSS_CARGO) test -q --target $(CROSS_TARGET) -p cedm-tests \
	    $(CROSS_TESTS) -- $(QEMU_SKIP)

# the aarch64 build end to end under qemu (scripts/test_aarch64.sh, on QEMU_E2E_CPU): the no_std
# driver, the C example against the aarch64 and the x86 `cedm replay`, one closed loop against
# the x86 build's (bounds measured, docs/aarch64.md). In `make test` since the test profile
# builds proc macros and build scripts unoptimised (Cargo.toml); it shares only the proc macros
# with test-aarch64-golden (models, runtime and serde are rebuilt, with other features).
QEMU_E2E_CPU ?= cortex-a76
CROSS_TEST_OUT := $(CROSS_OUT)/debug
test-aarch64-e2e: setup-cross
	$(CROSS_CARGO) build --profile test --target $(CROSS_TARGET) -p cedm-deploy -p cedm-capi
	cd nostd-check && $(CROSS_CARGO) build --release --target $(CROSS_TARGET)
	cp $(CROSS_OUT)/release/libcedm_nostd_check.a $(CROSS_TEST_OUT)/
	$(CARGO) build --release -p cedm-deploy $(DEPLOY_FEATURES)
	PY=$(PY) XCC=$(XCC) scripts/test_aarch64.sh $(CROSS_TEST_OUT) $(QEMU_E2E_CPU) target/release/cedm

# `make test` installs MuJoCo 2.2.2 wherever it can (`scripts/setup_mujoco22.sh --if-possible`:
# Debian's packages, with apt-get and root or sudo; about 15 s), then runs every test in a second
# make, which sees the headers and so turns the mujoco22 feature on (MUJOCO22, above); where it
# cannot, the script says why, and the last line of make test repeats it. MUJOCO22=0 skips both.
test:
	@if [ "$(origin MUJOCO22)" = file ] || [ "$(MUJOCO22)" != 0 ]; then scripts/setup_mujoco22.sh --if-possible; \
	else mkdir -p target && echo "MUJOCO22=0 was given" > target/mujoco22-skipped; fi
	@$(MAKE) --no-print-directory test-all
	@if [ -f $(MUJOCO22_HEADER) ] && [ "$(MUJOCO22)" != 0 -o "$(origin MUJOCO22)" = file ]; then \
	    echo "make test: every test passed, the MuJoCo 2.2.2 ones included"; \
	else echo "make test: every test passed; the MuJoCo 2.2.2 tests were skipped: $$(cat target/mujoco22-skipped 2>/dev/null || echo no 2.2.2 headers at $(MUJOCO22_HEADER))"; fi

test-all: setup golden test-rust nostd test-py capi test-aarch64 test-aarch64-golden test-aarch64-e2e

# the main job: the bundled Hopper CEDT and DT closed loop against their target, with the paper's
# metrics, EACE over the held-out targets, step latency, and Figure 2 (target/figure2-*.svg).
# Only the Rust build and the MuJoCo library: no python, no venv (README.md's set-up section).
RUN_ZOO := zoo/hopper-medium
run: build
	target/release/cedm eval --policy $(RUN_ZOO)/cedt.safetensors --episodes 20 \
	    --eace-dataset $(RUN_ZOO)/cedt.heldout.safetensors --plot target/figure2-cedt.svg --force
	target/release/cedm eval --policy $(RUN_ZOO)/dt.safetensors --episodes 20 \
	    --eace-dataset $(RUN_ZOO)/dt.heldout.safetensors --plot target/figure2-dt.svg --force

# every env at every level into data/ (D4RL sizes; TRANSITIONS=N scales down; THREADS=N, default
# every core, changes no byte). Trains ARS behaviour policies first (cached in data/ars); tens of
# minutes on 2 cores.
data: build
	scripts/make_data.sh

# retrain every bundled policy from `make data` outputs (resumable: runs/ keeps checkpoints;
# STEPS=N, LANES=N; a policy whose study trial finished in runs/study is taken from there), then
# remake zoo/cards.json and zoo/README.md with `cedm eval`
zoo: build
	scripts/zoo.sh
	$(PY) scripts/zoo_cards.py

# every kind at K = 50 and 100 for the long-context step benches (policy files only matter)
$(GOLDEN)/k100/.stamp: $(GOLDEN)/.stamp
	@for k in 50 100; do mkdir -p $(GOLDEN)/k$$k; for a in dt cedt dc cedc dmamba cedmamba; do \
	    $(PY) -m cedm_export golden --arch $$a --env hopper --context-len $$k --steps 2 --seed 3 \
	        --out-dir $(GOLDEN)/k$$k --force > /dev/null || exit 1; done; done
	@touch $@

bench: golden $(GOLDEN)/k100/.stamp
	$(CARGO) bench -p cedm-bench --bench bench_main

bench-sim: build
	$(PY) bench/sim_vs_gym.py

# cedm bench vs PyTorch eager, TorchScript and ONNX Runtime on one core (CORE=1), into docs/benchmarks.md
CORE ?= 1
bench-peers: build
	$(PY) bench/peers.py --core $(CORE)

# seconds per training step: train's CPU kernels against a plain eager loop, on one core (CORE=1)
bench-train: setup
	$(PY) bench/train_step.py --core $(CORE) --kinds dt,cedt,dc,cedc,dmamba

# the study (issue #19, docs/results.md): the grid's trials on a local Ray runtime, STUDY_LANES
# training lanes (default 1, one thread each) pinned to the cores CORE (default 1; e.g.
# `STUDY_LANES=2 CORE=0,1` when nothing else needs the machine), from a frozen copy of the exporter
# at HEAD and of the cedm binary (target/study-code), so that edits and rebuilds never reach a
# running sweep; results in study/results/ (commit them as they come), checkpoints in runs/study/
# (ignored). Stop it at any time: it resumes. Then the report. A dataset the grid needs and data/
# lacks (a fresh machine) is made first, as make data makes it (seed 0; a few minutes each).
GRID ?= study/grid.toml
STUDY_LANES ?= 1
study: build
	$(PY) -m cedm_export sweep --grid $(GRID) --missing-data | while read -r env level out; do \
	    taskset -c $(CORE) target/release/cedm datagen --env $$env --level $$level --cache data/ars --out $$out || exit 1; done
	rm -rf target/study-code && mkdir -p target/study-code && git archive HEAD exporter | tar -x -C target/study-code
	cp target/release/cedm target/study-code/cedm
	CEDM_STUDY_COMMIT=$$(git rev-parse --short=12 HEAD) PYTHONPATH=target/study-code/exporter \
	    taskset -c $(CORE) $(PY) -m cedm_export sweep --grid $(GRID) --lanes $(STUDY_LANES) \
	    --cedm $(CURDIR)/target/study-code/cedm
	$(MAKE) study-report

# copy the unfinished trials' checkpoints into study/checkpoints/ to commit: the next machine's
# make study resumes them (runs/ is not kept between machines)
study-save: setup
	$(PY) -m cedm_export sweep --grid $(GRID) --save

# the tables are read at STUDY_AT steps: by 30k the seed-0 learning curves' return had flattened
# (W1 on hopper-medium had not; the report's "Have the curves flattened" table shows both from the
# results); the recipe's 100k rows are in its step table
STUDY_AT ?= 30000
study-report: setup
	$(PY) -m cedm_export report --at $(STUDY_AT)

# the sweep end to end on a tiny grid (two trials of 4 steps) and a small generated dataset, into
# target/study-tiny (not study/results): what test_sweep runs, as a command
study-tiny: build
	mkdir -p target/study-tiny/data
	[ -f target/study-tiny/data/hopper-medium-replay.safetensors ] || target/release/cedm datagen --env hopper \
	    --level medium-replay --transitions 20000 --cache target/study-tiny/ars --out target/study-tiny/data/hopper-medium-replay.safetensors
	$(PY) -m cedm_export sweep --grid study/tiny.toml --root target/study-tiny --cedm $(CURDIR)/target/release/cedm
	$(PY) -m cedm_export report --results target/study-tiny/study/results --out target/study-tiny/results.md \
	    --figures target/study-tiny/figures

# MuJoCo 2.2.2 against 3.17: the open-loop gap per task and the bundled policies under each
physics-versions: build .venv/.cedm-setup
	@[ "$(MUJOCO22)" = 1 ] || { echo "physics-versions needs MuJoCo 2.2.2: run make setup MUJOCO22=1 first"; exit 1; }
	$(PY) scripts/physics_versions.py --cedm target/release/cedm

# ruff is pinned in exporter/requirements.txt (installed by setup); its settings are in ruff.toml
RUFF ?= $(PY) -m ruff
lint: setup
	$(CARGO) fmt --all --check
	$(CARGO) clippy --workspace --all-targets $(FEATURES) -- -D warnings
	cd nostd-check && $(CARGO) fmt --check
	cd nostd-check && $(CARGO) clippy --release -- -D warnings
	$(RUFF) check .
	$(RUFF) format --check .

fmt: setup
	$(CARGO) fmt --all
	cd nostd-check && $(CARGO) fmt
	$(RUFF) format .

clean:
	$(CARGO) clean
	rm -rf nostd-check/target

# bounded fuzzing on stable (proptest; docs/reliability.md): the policy loader, the data loaders
# of sim/ and deploy/, binning and metrics, FUZZ_CASES cases per target (a quarter for those
# that start a process per case), new random cases each run (FUZZ_SEED=S replays one); a few
# minutes on 2 cores. The seeds are tests/fuzz-corpus/ (scripts/make_fuzz_corpus.py).
FUZZ_CASES ?= 20000
FUZZ_TESTS := --test fuzz_policy --test fuzz_binning --test fuzz_data --test fuzz_files
fuzz: setup
	@mkdir -p target
	@set -o pipefail; FUZZ_CASES=$(FUZZ_CASES) $(CARGO) test -p cedm-tests -p cedm-deploy $(FUZZ_TESTS) \
	    -- --nocapture 2>&1 | tee target/fuzz.log | grep --line-buffered -E '^fuzz |^test result|panicked|FAILED|minimal input'
	@awk '/^fuzz .* executions/ {n += $$3; t += 1} END {print "make fuzz: " n " executions over " t " targets (FUZZ_CASES=$(FUZZ_CASES); log in target/fuzz.log)"}' target/fuzz.log

# a policy stepped a million times closed loop in MuJoCo (bench/src/bin/soak.rs): RSS and step
# latency per window, non-zero exit on RSS growth or p50 drift beyond the bounds it prints.
# STEPS=N shortens it, POLICY=FILE soaks another policy. Not part of `make test`.
soak: setup
	$(CARGO) build --release -p cedm-bench --bin soak
	target/release/soak --policy $(or $(POLICY),zoo/hopper-medium/dt.safetensors) --steps $(or $(STEPS),1000000)
