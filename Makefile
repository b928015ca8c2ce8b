# Two entry points: `make demo` (main job on the bundled sample) and `make test` (lint + tests).
# Both create the virtual environment on first use; nothing but Python 3.10+ is needed beforehand.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
# constraints-cpu.txt pins torch 2.13.0's CPU build (on the CI machines' local disk: installs in seconds;
# elsewhere from PyTorch's CPU index); the optional timm path needs torch 2.14.1 + torchvision 0.29.1
# instead (see README, "Pinned versions").
CONSTRAINTS ?= constraints-cpu.txt
STAMP  := $(VENV)/.installed

TIMM_VENV  ?= .venv-timm
TIMM_STAMP := $(TIMM_VENV)/.installed

.PHONY: demo test test-fast test-main test-timm weights default-model lite-model psm-model psm-sgbm-model lint format bench clean

$(STAMP): pyproject.toml $(CONSTRAINTS)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c $(CONSTRAINTS) -e ".[test,sample]"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) examples/elfnet.py demo

# The whole suite: lint, the main tests (after fetching the public PSMNet weights they use), and the
# timm-encoder tests in their own environment (timm needs torchvision, which needs torch 2.14.1).
test: test-main test-timm

test-main: $(STAMP) weights
	$(VENV)/bin/ruff check .
	$(PY) -m pytest --durations=25

# For development: lint and the tests not marked slow (see README, "Tests"); `make test` runs them all.
test-fast: $(STAMP) weights
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -m "not slow"

# The pinned, checksum-verified downloads: PSMNet's public weights and the photographs of the
# photo-based training scenes (evidential_fusion/data/photos.py); each is fetched once into ~/.cache.
weights: $(STAMP)
	$(PY) -m evidential_fusion_backbones.psmnet
	$(PY) -m evidential_fusion.data.fetch_photos

# Retrain the shipped default model from scratch: ELFNet-PSM on photo-based scenes (PSMNet's evidence
# head on photo scenes, then the attention branch and the fusion stage; about 2 hours on 2 CPU cores).
# RUN is the run folder (resumable: run again); the model file, its card and log land in $(RUN)/export/
# (shipped in backbones/elfnet/psm_photo/).
RUN ?= runs/default
PHOTO_HEAD := $(RUN)/evidence_head_kitti2015_photo.pt
$(PHOTO_HEAD): | weights
	mkdir -p $(RUN)
	$(PY) -m evidential_fusion_backbones.psmnet.train_head --output $@ --scene-kind photo --max-disparity 48
default-model: weights $(PHOTO_HEAD)
	$(PY) -m evidential_fusion_backbones.elfnet.train_psm --output-dir $(RUN)/psm --scene-kind photo --max-disparity 33 \
		--psmnet-head $(PHOTO_HEAD) --export $(RUN)/export

# Retrain the earlier default, ELFNet-lite on synthetic scenes (about 90 minutes on 2 CPU cores), and
# export it to backbones/elfnet/default/. LITE_RUN is the run folder (resumable).
LITE_RUN ?= runs/lite
lite-model: weights
	$(PY) -m evidential_fusion_backbones.elfnet.train_default --output-dir $(LITE_RUN) --export

# Train ELFNet-PSM (backbones/elfnet/psm.py: PSMNet's public weights ⊕ STTR-lite on its features) by
# its recipe, about 85 minutes on 2 CPU cores; the model file lands in $(PSM_RUN)/export/ (resumable:
# run again). Its measured run is recorded in backbones/elfnet/psm_run/.
PSM_RUN ?= runs/psm
psm-model: weights
	$(PY) -m evidential_fusion_backbones.elfnet.train_psm --output-dir $(PSM_RUN) --export

# Train ELFNet-PSM + SGBM (backbones/elfnet/train_psm_sgbm.py: the learnt branches of the shipped ELFNet-PSM,
# then every evidence head with OpenCV SGBM's as a third branch; about 15 minutes on 2 CPU cores), a candidate
# for the default that is not shipped (benchmarks/HISTORY.md says why); the model file lands in
# $(PSM_SGBM_RUN)/export/ (the stage is kept in the run folder and reused).
PSM_SGBM_RUN ?= runs/psm_sgbm
psm-sgbm-model: weights
	$(PY) -m evidential_fusion_backbones.elfnet.train_psm_sgbm --output-dir $(PSM_SGBM_RUN) --export $(PSM_SGBM_RUN)/export

$(TIMM_STAMP): pyproject.toml
	$(PYTHON) -m venv $(TIMM_VENV)
	$(TIMM_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(TIMM_VENV)/bin/python -m pip install --quiet torch==2.14.1 torchvision==0.29.1
	$(TIMM_VENV)/bin/python -m pip install --quiet -e ".[timm,test,sample]"
	touch $(TIMM_STAMP)

test-timm: $(TIMM_STAMP)
	EVIDENTIAL_FUSION_REQUIRE_TIMM=1 $(TIMM_VENV)/bin/python -m pytest tests/backbones/test_timm_gwc.py

lint: $(STAMP)
	$(VENV)/bin/ruff check .

format: $(STAMP)
	$(VENV)/bin/ruff format .

bench: $(STAMP)
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) $(TIMM_VENV) .pytest_cache .ruff_cache .hypothesis
