# AUS online resilient recovery: one entry point for set-up, tests, benchmarks and runs.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
PACKAGES := ros2_ws/src/aus_sim ros2_ws/src/aus_policy ros2_ws/src/aus_msgs_py
OUT ?= runs

.PHONY: setup setup-foxglove setup-ray lint test test-fast bench bench-realtime faults run eval eval-budget eval-learned eval-rollout eval-rollout-sampled expert student-greedy2 student-at-scale robustness lambda-grid ablations reproduce reproduce-quick readme train train-smoke clean help

help:
	@echo "make setup   create .venv with everything installed (entry points in .venv/bin)"
	@echo "make setup-foxglove  also install foxglove-sdk, for the live view (aus-view, aus-run --foxglove)"
	@echo "make setup-ray  also install Ray (aus_policy's ray extra) for aus-eval --backend ray"
	@echo "make test    set up if needed (with the optional libraries of examples/, the live view and Ray), then run the whole test suite (the CI gate)"
	@echo "make lint    ruff: lint and formatting (ruff.toml, 120 columns); make test and test-fast run it first"
	@echo "make test-fast  the test suite without the tests marked slow"
	@echo "make bench   env step, policy decisions (and where the learned ones spend them), Greedy-B against the naive loop and one lookahead, message codecs, two-process step latency on one host and across a veth link between two network namespaces (median, p99; under 15 min) -> $(OUT)/bench"
	@echo "make bench-realtime  the live system in two processes (aus-policy, aus-sim --mode realtime) at fixed rates: the student, Greedy-B, KCOM and MDN with B = auto, SA/DA/IA/MA at 50 % x 3 seeds, 1,000 nodes at 10 Hz and 10,000 nodes at the fastest rate of 10..0.5 Hz the student sustains with no missed step; R, R_auc, missed and stale steps, decision p50/p99 (not in make bench: ~30 min to 1 h, longer the slower that rate; PUBLISH=1 also writes docs/results/realtime.md) -> $(OUT)/bench-realtime"
	@echo "make faults  issue 17's recorder figures: aus-record SIGKILLed 20 times at random moments at 185 and 1,000 nodes (and the recorder before crash safety, git 3f8ccdc), unreadable bags and messages lost in closed and open episodes against a witness recorder; the throughput cost of crash safety at 185 and 10,000 nodes; then the live system under a flood of 10,073 bad messages, a rogue racing the policy, 20 signals per node and the largest failure burst at 10,000 nodes (~45 min; PUBLISH=1 also writes docs/results/faults.md) -> $(OUT)/faults"
	@echo "make eval    every baseline over 12 scenarios x 10 seeds (~2 min) -> $(OUT)/eval"
	@echo "             (every eval target and robustness: a rerun replaces its earlier outputs, aus-eval --overwrite; RESUME=1 finishes an interrupted one instead, --resume; BACKEND=ray [ADDRESS=HOST:PORT] runs their episodes on Ray)"
	@echo "make eval-budget  the auto action budget (SPEC 2.7): the baselines at 185 nodes (B = 1) and 1,000 nodes (B = 6), 12 scenarios x 10 seeds, restoration per cell side by side (~13 min; a rerun replaces it) -> $(OUT)/eval-budget-*"
	@echo "make eval-learned  the shipped learned policies (models/: student, teacher, CGPPO, EGCN) and every baseline, the same grid, paired against the student (~4 min; a rerun replaces it) -> $(OUT)/eval-learned"
	@echo "make run     the main job: one live episode (aus-run, the shipped student, MA at 50 %), recorded -> $(OUT)/demo-*"
	@echo "make eval-rollout  the rollout planner (Greedy's top 4 and the no-op, each scored by simulating the rest of the episode with Greedy) against Greedy, 12 scenarios x 30 seeds (~12 min; a rerun replaces it) -> $(OUT)/eval-rollout"
	@echo "make eval-rollout-sampled  the same with each candidate averaged over 4 sampled futures of the attack (~40 min; a rerun replaces it, RESUME=1 finishes an interrupted one) -> $(OUT)/eval-rollout-sampled"
	@echo "make expert  expert iteration: the rollout planner (K = 8) distilled into the shipped student, one DAgger round (~35 min) -> $(OUT)/expert (remove an earlier one first)"
	@echo "make student-greedy2  issue 21: greedy2's episodes as bags, the shipped student as a reranking head (Greedy's top 16, next-step features) cloned from them (~20 min) -> $(OUT)/student-greedy2 (remove an earlier one first)"
	@echo "make student-at-scale  issue 16: Greedy-B's episodes at 185-1,000 nodes (B = auto) as bags, the shipped student distilled from every choice of their action lists, validated at 185 and 1,000 nodes (~1 h) -> $(OUT)/student-at-scale (remove an earlier one first)"
	@echo "make robustness  the paper's Fig. 4 grid: the same policies at 40/50/60 % damage x 4 attack modes x 50 topologies (~18 min; a rerun replaces it) -> $(OUT)/robustness (robustness.png)"
	@echo "make lambda-grid  the paper's Fig. 5: students over lambda_KD:lambda_PaC, trained offline from 176 recorded episodes of the shipped teacher, validation and test R (~21 min) -> $(OUT)/lambda-grid"
	@echo "make ablations  Table 3's checkpoints for models/: w/o MGE and w/o mask (the teacher's recipe, the same GA demonstrations), KD-only and PaC-only (offline on the bags of a student distilled from models/teacher.ckpt), as make train trains them (~45 min) -> $(OUT)/ablations, copied to models/ (remove an earlier run first)"
	@echo "make reproduce  the paper's experiments from the shipped models (Table 2 with Table 3's ablations at >= 30 seeds, Fig 4, the 2-D Fig 5 grid, Fig 6's learning curves to 2,000 episodes, Table 4's timings), one report with the paper's numbers and a verdict per result (~3 h; a rerun skips the finished experiments) -> $(OUT)/reproduce, docs/reproduction.md"
	@echo "make reproduce-quick  the same code on a tiny budget (~3 min) -> $(OUT)/reproduce-quick/reproduction.md"
	@echo "make readme  rewrite README's quoted blocks from the reports they quote (docs/results, docs/reproduction.md); make test fails while one is stale"
	@echo "make train   the whole MPGPD-RC pipeline from scratch (GA demonstrations, teacher, student, learned baselines, ablations, evaluation; about an hour, the learned baselines in a second process) -> $(OUT)/train (remove an earlier one first)"
	@echo "make train-smoke  the same pipeline on a tiny budget (about 30 s) -> $(OUT)/train-smoke"
	@echo "make clean   remove .venv, $(OUT)/ (every run, bag and report in it) and the pytest cache"

# PYTHONWARNINGS=ignore: setuptools warns, for every editable install, that folders named like
# the package may shadow it; not our case, and 40 lines of it hid the real output.
$(STAMP): requirements.txt $(foreach p,$(PACKAGES),$(p)/setup.py)
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found (Python 3.11 is required)"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -r requirements.txt
	PYTHONWARNINGS=ignore $(BIN)/pip install --quiet $(foreach p,$(PACKAGES),-e $(p))
	touch $(STAMP)

setup: $(STAMP)

# Optional extras of aus_policy, never in the default install; `make test` installs both (requirements-examples.txt).
setup-foxglove: $(STAMP)  # the live view in Foxglove: aus-view, aus-run --foxglove
	PYTHONWARNINGS=ignore $(BIN)/pip install --quiet -e 'ros2_ws/src/aus_policy[foxglove]'

setup-ray: $(STAMP)  # aus-eval --backend ray (about 250 MB installed, half a minute)
	PYTHONWARNINGS=ignore $(BIN)/pip install --quiet -e 'ros2_ws/src/aus_policy[ray]'

# The test gate also installs the optional libraries of examples/ (SB3, sb3-contrib, torch-geometric),
# of the live view (foxglove-sdk, and websockets for its test client) and Ray, so that their tests run
# rather than skip; `make setup` leaves them out.
EXAMPLES_STAMP := $(VENV)/.examples-installed
$(EXAMPLES_STAMP): $(STAMP) requirements-examples.txt ros2_ws/src/aus_policy/setup.py
	PYTHONWARNINGS=ignore $(BIN)/pip install --quiet -r requirements-examples.txt
	touch $(EXAMPLES_STAMP)

lint: $(EXAMPLES_STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: lint
	$(BIN)/python -m pytest -q tests

test-fast: lint
	$(BIN)/python -m pytest -q -m "not slow" tests

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_env.py --out $(OUT)/bench
	$(BIN)/python benchmarks/bench_policies.py --out $(OUT)/bench
	$(BIN)/python benchmarks/bench_budget.py --out $(OUT)/bench
	$(BIN)/python benchmarks/bench_breakdown.py --out $(OUT)/bench
	$(BIN)/python benchmarks/bench_codecs.py --out $(OUT)/bench
	$(BIN)/python benchmarks/bench_latency.py --link both --out $(OUT)/bench
	$(BIN)/python benchmarks/bench_collect.py --out $(OUT)/bench

# Issue 16, part 6: real time at scale. Long, so not part of `make bench`; the rules (the rate ladder,
# missed and stale steps) are in benchmarks/bench_realtime.py --help and in the report's header.
bench-realtime: $(STAMP)
	$(BIN)/python benchmarks/bench_realtime.py --out $(OUT)/bench-realtime $(if $(PUBLISH),--publish)

# aus-eval refuses an --out that holds a run unless told what to do with it: these targets are meant
# to be rerun (after a change, say), so a rerun replaces the earlier outputs; RESUME=1 finishes an
# interrupted run instead (Ctrl-C keeps the finished episodes).
EVAL_RERUN = $(if $(RESUME),--resume,--overwrite)
# BACKEND=ray [ADDRESS=HOST:PORT] runs the episodes of every eval target, robustness and the demonstrations
# as Ray tasks (make setup-ray), on a new local instance or the cluster at ADDRESS (README, "Evaluating on a Ray cluster").
RAY_OPTIONS = $(if $(BACKEND),--backend $(BACKEND)) $(if $(ADDRESS),--address $(ADDRESS))

# Issue 17, part 1: crash-safe recording, measured (the rules are in benchmarks/fault_recorder_kills.py --help).
faults: $(STAMP)
	$(BIN)/python benchmarks/fault_recorder_kills.py --sizes 185,1000 --kills 20 --delay 1,10 --baseline 3f8ccdc --out $(OUT)/faults $(if $(PUBLISH),--publish)
	$(BIN)/python benchmarks/fault_attacks.py --out $(OUT)/faults $(if $(PUBLISH),--publish)

eval: $(STAMP)
	$(BIN)/aus-eval --policies sr,rn,mdn,greedy,kcom,ga --scenarios SA,DA,IA,MA --damage 0.25,0.5,0.75 --seeds 10 $(EVAL_RERUN) $(RAY_OPTIONS) --out $(OUT)/eval

# SPEC 2.7: is a 1,000-node swarm with B = auto = ceil(N / 185) about as hard as the 185-node one?
BUDGET_POLICIES := greedy,kcom,mdn,rn,sr
eval-budget: $(STAMP)
	$(BIN)/aus-eval --policies $(BUDGET_POLICIES) --nodes 185 --budget auto --seeds 10 $(EVAL_RERUN) $(RAY_OPTIONS) --out $(OUT)/eval-budget-185
	$(BIN)/aus-eval --policies $(BUDGET_POLICIES) --nodes 1000 --budget auto --seeds 10 $(EVAL_RERUN) $(RAY_OPTIONS) --out $(OUT)/eval-budget-1000
	$(BIN)/python benchmarks/restoration_by_size.py $(OUT)/eval-budget-185 $(OUT)/eval-budget-1000 --policy greedy

# The issue-4 comparison from the shipped checkpoints, without training (they are one `make
# train`'s: models/*.ckpt are its student, teacher, cgppo and egcn best.ckpt).
LEARNED := student:models/student.ckpt,teacher:models/teacher.ckpt,cgppo:models/cgppo.ckpt,egcn:models/egcn.ckpt
eval-learned: $(STAMP)
	$(BIN)/aus-eval --policies $(LEARNED),sr,rn,mdn,greedy,kcom,ga --seeds 10 --reference student $(EVAL_RERUN) $(RAY_OPTIONS) --out $(OUT)/eval-learned

# Issue 21: rollout policy improvement over Greedy, online (it never sees the attack), paired against Greedy.
eval-rollout: $(STAMP)
	$(BIN)/aus-eval --policies rollout,greedy --seeds 30 --reference greedy $(EVAL_RERUN) $(RAY_OPTIONS) --out $(OUT)/eval-rollout

eval-rollout-sampled: $(STAMP)
	$(BIN)/aus-eval --policies rollout,greedy --seeds 30 --reference greedy --rollout-samples 4 $(EVAL_RERUN) $(RAY_OPTIONS) --out $(OUT)/eval-rollout-sampled

# The planner distilled into the shipped student from its bags, then DAgger on the student's own states
# (the shipped teacher's MGE gives the PaC codes); `make train` runs the same as its stage `expert`.
expert: $(STAMP)
	$(BIN)/python training/expert_iteration.py --init models/student.ckpt --encoder models/teacher.ckpt --candidates 8 \
		--learning-rate 1e-3 --dagger-rounds 1 --out $(OUT)/expert

# Issue 21: a student that departs from Greedy where greedy2 does. greedy2's episodes as bags, and the
# shipped student turned into a reranking head (Greedy's top 16 and the no-op, greedy2's own K, with
# next-step features) cloned from them; its greedy bias and feature weights need the larger step size to move
# (docs/results/rollout-185-nodes.md, "A reranking student cloned from greedy2").
student-greedy2: $(STAMP)
	$(BIN)/python training/record_demos.py --policy greedy2 --episodes 256 --seed 1 $(RAY_OPTIONS) --out $(OUT)/student-greedy2/demos
	$(BIN)/python training/train_student.py --bags $(OUT)/student-greedy2/demos --init models/student.ckpt --encoder models/teacher.ckpt \
		--rerank 16 --epochs 16 --batch-episodes 8 --learning-rate 1e-2 --validation-seeds 2 --validate-every 4 --seed 1 \
		--threads 1 --out $(OUT)/student-greedy2/student

# Issue 16, part 4: one student for every size. Greedy-B's episodes at 185 to 1,000 nodes (B = auto)
# as bags, and the shipped student distilled from every choice of their action lists (behaviour
# cloning; the shipped student's own MGE gives the PaC codes: 2,000-node states and the teacher's
# wider MGE make reading the bags take most of an hour), validated at 185 and 1,000 nodes.
SCALE_SIZES := 185,500,1000
student-at-scale: $(STAMP)
	$(BIN)/python training/record_demos.py --policy greedy --nodes $(SCALE_SIZES) --budget auto --episodes 72 --seed 1 $(RAY_OPTIONS) --out $(OUT)/student-at-scale/demos
	$(BIN)/python training/train_student.py --bags $(OUT)/student-at-scale/demos --init models/student.ckpt --encoder models/student.ckpt \
		--epochs 4 --batch-episodes 8 --learning-rate 1e-3 --validation-nodes 185,1000 --budget auto --validation-seeds 1 --validate-every 2 \
		--seed 1 --out $(OUT)/student-at-scale/student

# The paper's Fig. 4: mean R +- std over 50 topologies at 40, 50 and 60 % damage per attack mode.
robustness: $(STAMP)
	$(BIN)/aus-eval --policies $(LEARNED),sr,rn,mdn,greedy,kcom,ga --damage 0.4,0.5,0.6 --seeds 50 --reference student $(EVAL_RERUN) $(RAY_OPTIONS) --out $(OUT)/robustness

# The paper's Fig. 5: the student's R over its loss weights, offline from one set of teacher
# bags: rollouts of the shipped teacher, recorded into $(OUT)/lambda-grid/bags on the first run
# (a make train run's student bags work too: lambda_grid.py --bags $(OUT)/train/student/bags).
lambda-grid: $(STAMP)
	$(BIN)/python training/lambda_grid.py --teacher models/teacher.ckpt --out $(OUT)/lambda-grid

# Issue 18, part 5: the ablation checkpoints, shipped next to the others. The pipeline's own stages on
# the shipped teacher (copied in as the run's teacher): its demonstrations, the student whose bags
# KD-only and PaC-only learn from, and the two PPO variants.
ABLATION_CKPTS := wo-mge wo-mask kd-only pac-only
ablations: $(STAMP)
	mkdir -p $(OUT)/ablations/teacher && cp models/teacher.ckpt $(OUT)/ablations/teacher/best.ckpt
	$(BIN)/python training/pipeline.py --budget full --seed 1 --only demos,student,baselines,ablations --baselines wo-mge,wo-mask --out $(OUT)/ablations
	$(foreach m,$(ABLATION_CKPTS),cp $(OUT)/ablations/$(m)/best.ckpt models/$(m).ckpt &&) true

# README's blocks quoted from generated reports (<!-- include PATH --> ... <!-- /include -->), rewritten
# from them; make test fails while one differs (tests/test_readme.py).
readme: $(STAMP)
	$(BIN)/python tools/sync_readme.py

reproduce: $(STAMP)
	$(BIN)/python training/reproduce.py --budget full --out $(OUT)/reproduce --report docs/reproduction.md

reproduce-quick: $(STAMP)
	$(BIN)/python training/reproduce.py --budget quick --out $(OUT)/reproduce-quick --report $(OUT)/reproduce-quick/reproduction.md

train: $(STAMP)
	$(BIN)/python training/pipeline.py --budget full --seed 1 $(RAY_OPTIONS) --out $(OUT)/train

train-smoke: $(STAMP)
	rm -rf $(OUT)/train-smoke
	$(BIN)/python training/pipeline.py --budget smoke --seed 1 $(RAY_OPTIONS) --out $(OUT)/train-smoke

# The live system in one process (aus-run): simulator, the shipped MPGPD-RC student
# (models/student.ckpt, from `make train`) and recorder nodes on one executor, lockstep, on
# the first evaluation topology (185 nodes, seed 1000000: the demo proportions, the same
# episode as `aus-eval --seeds 1`) under MA at 50 % damage. POLICY=greedy runs a baseline.
POLICY ?= student:models/student.ckpt
RUN_DIR ?= $(OUT)/demo-$(shell date +%Y%m%d-%H%M%S)
run: $(STAMP)
	$(BIN)/aus-run --mode lockstep --nodes 185 --seed 1000000 --scenario MA --damage 0.5 \
		--policy $(POLICY) --record --out $(RUN_DIR) --progress

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
