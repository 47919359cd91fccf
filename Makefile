# One entry point for people and CI. `make run` and `make test` work on a fresh machine.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: venv install system-deps lint mypy-tree typecheck test run bench proto clean clients-setup clients-test clients-python clients-cpp demo

venv: $(BIN)/python
$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# Reinstall when the package definition changes.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e ".[train,serve,dev,conformance]"
	$(BIN)/python -c "from pepnet.model import kernels; kernels.available()"  # build them now, once
	touch $(STAMP)
install: $(STAMP)

# The Debian packages the tests need (the C++ SDK's, the image test's): apt-get installs what is
# missing, as root; a clear message otherwise. .ci/run calls the same script.
system-deps:
	bash scripts/system-deps.sh

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# mypy sees the installed layout through a tree of links (pyproject.toml says why), all of pepnet
MYPY_TREE := .mypy_cache/pepnet-tree
mypy-tree:
	rm -rf $(MYPY_TREE) && mkdir -p $(MYPY_TREE)/pepnet
	ln -s $(CURDIR)/pepnet/*.py $(MYPY_TREE)/pepnet/
	for d in model export server; do ln -s $(CURDIR)/$$d $(MYPY_TREE)/pepnet/$$d; done
typecheck: install mypy-tree
	MYPYPATH=$(MYPY_TREE):$(CURDIR)/clients/python/src $(BIN)/mypy -p pepnet
	$(BIN)/mypy clients/python/src

test: system-deps lint typecheck clients-setup clients-cpp
	$(BIN)/pytest

run: install
	$(BIN)/pepnet serve

bench: install
	$(BIN)/python bench/bench_model.py

# Regenerate the gRPC/protobuf stubs from proto/ (tests/test_server_proto.py fails when they are stale).
proto: install
	$(BIN)/python server/gen_proto.py
	$(BIN)/python clients/python/gen_proto.py

# The TypeScript SDK (docs/CLIENTS.md): npm ci from its lock file (again when the lock changes), then tsc.
# pytest's tests/test_client_typescript.py runs its node tests against a real server once it is built.
TS := clients/typescript
$(TS)/node_modules/.installed: $(TS)/package-lock.json
	cd $(TS) && npm ci --no-audit --no-fund --ignore-scripts
	touch $@
# evo (PyPI) reads the TUM files `pepnet-client stream` writes; tests/test_client_files.py runs its reader.
$(VENV)/.evo-installed: | $(STAMP)
	$(BIN)/pip install --quiet "evo==1.38.1"
	touch $@
clients-setup: $(TS)/node_modules/.installed $(VENV)/.evo-installed
	cd $(TS) && npm run --silent build

# The Python SDK into the venv (editable; hatchling writes nothing into clients/python), for `pepnet demo`.
$(VENV)/.client-installed: clients/python/pyproject.toml | $(STAMP)
	$(BIN)/pip install --quiet --no-deps -e clients/python
	touch $@
clients-python: $(VENV)/.client-installed

# Serve the bundled model, stream a simulated sequence through the Python SDK, plot (demo/trajectory.png).
demo: install clients-python
	$(BIN)/pepnet demo --out demo

# The C++ SDK (clients/cpp, docs/CLIENTS.md): configure build/cpp once, build, and run ctest (the vectors,
# the checks, the reader, find_package from an install). pytest's tests/test_client_cpp.py then runs
# its tests against real servers. Needs Debian's gRPC, protobuf, GoogleTest and nlohmann-json (system-deps).
CPP_BUILD := build/cpp
$(CPP_BUILD)/build.ninja: | system-deps
	cmake -S clients/cpp -B $(CPP_BUILD) -G Ninja -DCMAKE_BUILD_TYPE=Release
clients-cpp: $(CPP_BUILD)/build.ninja
	cmake --build $(CPP_BUILD)
	ctest --test-dir $(CPP_BUILD) --output-on-failure

clients-test: install system-deps clients-setup clients-cpp
	cd $(TS) && npm test
	$(BIN)/pytest tests/test_client_vectors.py tests/test_client_python.py tests/test_client_typescript.py \
		tests/test_client_cpp.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
