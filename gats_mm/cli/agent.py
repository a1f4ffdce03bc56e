"""The agent's commands (section 4): ``gats-mm train agent|goal``, ``gats-mm agent
demos|views|add-positions|relabel|eval|find|rollout`` and ``gats-mm eval agent``.

The parsers need only argparse and the choice lists; each command imports what it runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gats_mm.flags import COUNT, FRACTION, NON_NEGATIVE, POSITIVE, ranged, with_example
from gats_mm.paths import AGENT_VQ, DEFAULT_AGENT, DEFAULT_VIT, DEFAULT_VQ

DEFAULT_GUIDANCE = 0.5  # the paper's λ for the agent (section 4, Language-Table results)
CAMERA_CHOICES = ("top", "side")  # gats_mm.world.scene.CAMERAS
LANGUAGE_CHOICES = ("lm", "minilm")  # gats_mm.models.languages.LANGUAGES
PRIVILEGED = ("named", "goal", "reference", "family")  # gats_mm.agent.privileged.PARTS
AGENT_VQ_HELP = f"VQ tokenizer folder (default {AGENT_VQ}, unmerged codes, the ones the shipped agent learnt from)"


def add_train_parser(train) -> None:
    """``gats-mm train agent``."""
    stage = train.add_parser(
        "agent",
        help="the agent: action model and GATS from scratch, LM and vision model frozen (behaviour cloning)",
        **with_example("gats-mm train agent --demos data/demos4 --out runs/agent/model"),
    )
    stage.set_defaults(handler=run)
    stage.add_argument(
        "--demos",
        type=Path,
        nargs="+",
        required=True,
        help="demonstrations folders (`gats-mm agent demos`, `gats-mm agent relabel`); the first's are held out",
    )
    out = Path("runs/agent/model")  # never the shipped checkpoint unless named
    stage.add_argument("--out", type=Path, default=out, help=f"checkpoint folder (default {out})")
    stage.add_argument(
        "--vision",
        dest="vit",
        metavar="VISION",
        type=Path,
        default=DEFAULT_VIT,
        help=f"the pretrained ViT (default {DEFAULT_VIT})",
    )
    # The flag's first name, kept working; --vision is the vision checkpoint's name in every command.
    stage.add_argument("--vit", dest="vit_deprecated", type=Path, default=None, help=argparse.SUPPRESS)
    stage.add_argument("--steps", type=POSITIVE, default=1500, help="optimiser steps (default 1500)")
    stage.add_argument("--seed", type=COUNT, default=0, help="random seed (default 0)")
    stage.add_argument("--batch-size", type=POSITIVE, default=16, help="windows per step (default 16)")
    stage.add_argument("--window", type=POSITIVE, default=4, help="environment steps per training window (default 4)")
    stage.add_argument(
        "--context", type=POSITIVE, default=4, help="frames the vision and action models see (default 4, the paper's)"
    )
    stage.add_argument("--lr", type=ranged(float, 1e-12), default=1e-3, help="peak learning rate (default 1e-3)")
    stage.add_argument("--warmup", type=COUNT, default=100, help="linear warm-up steps (default 100)")
    stage.add_argument(
        "--instruction-drop", type=FRACTION, default=0.02, help="instruction drop probability (default 0.02)"
    )
    stage.add_argument(
        "--no-vision-steering", action="store_true", help="GATS steers the action model only (Table 1's ablation)"
    )
    stage.add_argument(
        "--no-proprioception", action="store_true", help="the action model does not read the effector's position"
    )
    stage.add_argument("--cameras", nargs="+", choices=CAMERA_CHOICES, default=None, help="default: all recorded")
    stage.add_argument(
        "--language",
        choices=LANGUAGE_CHOICES,
        default="lm",
        help="frozen instruction encoder: the ViT's LM, or MiniLM from its wheel (needs gats-mm[hf]; default lm)",
    )
    stage.add_argument(
        "--init",
        type=Path,
        default=None,
        help="start from this agent checkpoint's trained weights (a curriculum's earlier stage; "
        "its configuration replaces the model flags)",
    )
    stage.add_argument(
        "--find-weight",
        type=NON_NEGATIVE,
        default=0.0,
        help="weight of the loss of finding the named block in the frame (gats_mm.agent.find; default 0: off)",
    )
    stage.add_argument(
        "--find-goal",
        action="store_true",
        help="the finder also reads where the named block is to go (needs --find-weight)",
    )
    stage.add_argument(
        "--find-reference",
        action="store_true",
        help="the finder also finds the instruction's second block, the reference (needs --find-weight)",
    )
    stage.add_argument(
        "--find-final",
        action="store_true",
        help="the finder reads the top camera's final states, after every GATS layer (needs --find-weight)",
    )
    stage.add_argument(
        "--find-bins",
        type=POSITIVE,
        default=None,
        help="position bins per axis of the finder's read-outs (needs --find-weight; default: the action's 9)",
    )
    stage.add_argument(
        "--keypoint",
        action="store_true",
        help="feed the action stream where the finder marks the named block, a soft-argmax of its patches "
        "(needs --find-weight; not the paper's recipe)",
    )
    stage.add_argument(
        "--privileged",
        nargs="+",
        choices=PRIVILEGED,
        default=(),
        help="a diagnostic, not the paper's recipe: tell the action model these parts of the simulator's state "
        "at every step, in training and in eval (gats_mm.agent.privileged)",
    )
    stage.add_argument(
        "--privileged-drop",
        type=FRACTION,
        nargs="+",
        default=0.0,
        help="probability that a training window is told zeros in place of --privileged, so that the finder "
        "also marks the blocks from the frame alone, as `gats-mm train goal`'s rollouts need; one, or one per "
        "--demos folder (default 0)",
    )
    stage.add_argument(
        "--perception-split",
        action="store_true",
        help="the windows --privileged-drop tells zeros train the finder alone, the told ones the policy alone",
    )
    stage.add_argument(
        "--untold-effector",
        action="store_true",
        help="the windows --privileged-drop tells zeros are told zeros for the effector's position too",
    )
    stage.add_argument(
        "--state-head",
        type=POSITIVE,
        default=None,
        metavar="WIDTH",
        help="sum the action head's logits with those of an MLP of this hidden width on the told state and the "
        "effector's position (gats_mm.agent.privileged.StateHead; default none)",
    )
    stage.add_argument(
        "--state-head-only",
        action="store_true",
        help="tell --privileged to the state head alone, not to the action model: a rollout then marks the blocks "
        "in its policy's own pass, one pass a step (needs --state-head)",
    )
    stage.add_argument(
        "--state-head-steps",
        type=COUNT,
        default=0,
        help="before the run, fit the state head alone for this many steps of 512 frames (default 0)",
    )
    stage.add_argument(
        "--shares",
        type=NON_NEGATIVE,
        nargs="+",
        default=None,
        help="share of the training windows drawn from each --demos folder (default: their share of the episodes)",
    )
    stage.add_argument("--val-episodes", type=POSITIVE, default=64, help="demonstrations held out (default 64)")
    stage.add_argument(
        "--val-every", type=POSITIVE, default=100, help="steps between validations on them (default 100)"
    )
    stage.add_argument(
        "--log",
        type=Path,
        default=None,
        help="JSON-lines log; its resumable states go in LOG.states/ (default: log.jsonl beside --out)",
    )
    stage.add_argument(
        "--preset", choices=("tiny", "paper"), default="tiny", help="model sizes (gats_mm.models.presets; default tiny)"
    )
    stage.add_argument("--gats-heads", type=POSITIVE, default=None, help="GATS attention heads (default: the preset's)")
    stage.add_argument(
        "--resume", action="store_true", help="continue the run logged at --log from its last saved state (LOG.states/)"
    )
    stage.add_argument(
        "--overwrite", action="store_true", help="start afresh even where --out or --log holds another run (lost)"
    )
    stage.add_argument(
        "--device", default=None, help="where a single-process run trains, e.g. cpu, cuda (default: CUDA when present)"
    )


def add_goal_parser(train) -> None:
    """``gats-mm train goal``."""
    stage = train.add_parser(
        "goal",
        help="fit a goal estimator for an agent told the goal: its rollouts then estimate the goal from the "
        "instruction and the first frame (gats_mm.agent.goal; not the paper's recipe)",
        **with_example("gats-mm train goal --agent data/told-ft --demos data/demos4 --out runs/goal/model"),
    )
    stage.set_defaults(handler=run)
    stage.add_argument(
        "--agent",
        type=Path,
        required=True,
        help="agent trained with --find-reference and --privileged named goal (with --privileged-drop), "
        "or --privileged goal --keypoint",
    )
    stage.add_argument(
        "--demos", type=Path, required=True, help="demonstrations folder with recorded positions, to check it on"
    )
    stage.add_argument("--out", type=Path, required=True, help="checkpoint folder: the agent with its estimator")
    stage.add_argument(
        "--starts", type=POSITIVE, default=100_000, help="training-split episode starts to fit on (default 100000)"
    )
    stage.add_argument("--steps", type=POSITIVE, default=10000, help="optimiser steps (default 10000)")
    stage.add_argument("--batch-size", type=POSITIVE, default=256, help="starts per step (default 256)")
    stage.add_argument(
        "--seed", type=COUNT, default=1, help="seed of the starts and the fit (default 1; demonstrations use 0)"
    )
    stage.add_argument(
        "--held-out", type=POSITIVE, default=500, help="check on the first steps of --demos' last N successful episodes"
    )
    stage.add_argument("--json", type=Path, default=None, help="also write the held-out distances to this JSON file")


def _recording_arguments(parser) -> None:
    """The options ``gats-mm agent demos`` and ``views`` share: the scenes, cameras, processes and tokenizer."""
    parser.add_argument("--blocks", type=ranged(int, 1, 8), default=4, help="blocks per scene (default 4)")
    parser.add_argument("--cameras", nargs="+", choices=CAMERA_CHOICES, default=["top"], help="default: top")
    parser.add_argument("--workers", type=POSITIVE, default=None, help="processes (default: one per core)")
    parser.add_argument("--vq", type=Path, default=DEFAULT_VQ, help=f"VQ tokenizer folder (default {DEFAULT_VQ})")


def add(commands) -> None:
    """``gats-mm agent demos|views|add-positions|relabel|eval|find|rollout``."""
    agent = commands.add_parser("agent", help="the MuJoCo agent: demonstrations, evaluation, rollouts")
    agent.set_defaults(handler=run)
    actions = agent.add_subparsers(dest="action", metavar="ACTION", required=True)
    demos = actions.add_parser(
        "demos",
        help="record scripted-expert demonstrations (parallel, resumable)",
        **with_example("gats-mm agent demos --episodes 10000 --out data/demos4 --seed 0"),
    )
    demos.add_argument("--episodes", type=POSITIVE, required=True, help="episodes to record")
    demos.add_argument("--out", type=Path, required=True, help="demonstrations folder")
    demos.add_argument("--seed", type=COUNT, default=0, help="seed of the episode stream (default 0)")
    _recording_arguments(demos)

    views = actions.add_parser(
        "views",
        help="record frames whose effector is placed apart from the named block, for the finder "
        "(gats_mm.agent.views; parallel, resumable)",
        **with_example("gats-mm agent views --episodes 5000 --out data/views"),
    )
    views.add_argument("--episodes", type=POSITIVE, required=True, help="expert episodes to take views of")
    views.add_argument("--per-episode", type=POSITIVE, default=4, help="views of each episode (default 4)")
    views.add_argument("--out", type=Path, required=True, help="views folder (the demonstrations' format)")
    views.add_argument("--seed", type=COUNT, default=2, help="seed of the episode stream (default 2)")
    _recording_arguments(views)

    positions = actions.add_parser(
        "add-positions",
        help="add the named block's, its goal's and the reference block's positions to demonstrations recorded "
        "without them (a replay)",
        **with_example("gats-mm agent add-positions data/demos10k"),
    )
    positions.add_argument("folder", type=Path, help="demonstrations folder")
    positions.add_argument("--workers", type=POSITIVE, default=None, help="processes (default: one per core)")

    relabel = actions.add_parser(
        "relabel",
        help="record an agent's own states with the expert's actions (DAgger, gats_mm.agent.dagger)",
        **with_example("gats-mm agent relabel --episodes 1000 --out data/relabelled"),
    )
    relabel.add_argument("--checkpoint", type=Path, default=DEFAULT_AGENT, help=f"agent (default {DEFAULT_AGENT})")
    relabel.add_argument("--episodes", type=POSITIVE, required=True, help="episodes to run")
    relabel.add_argument("--out", type=Path, required=True, help="demonstrations folder")
    relabel.add_argument("--seed", type=COUNT, default=1, help="seed of the episode stream (default 1)")
    relabel.add_argument("--guidance", type=NON_NEGATIVE, default=DEFAULT_GUIDANCE, help="λ (default 0.5)")
    relabel.add_argument("--batch-size", type=POSITIVE, default=25, help="environments stepped together (default 25)")
    relabel.add_argument("--blocks", type=ranged(int, 1, 8), default=4, help="blocks per scene (default 4)")
    relabel.add_argument("--vq", type=Path, default=DEFAULT_VQ, help=f"VQ tokenizer folder (default {DEFAULT_VQ})")
    relabel.add_argument("--argmax", action="store_true", help="act on the likeliest bins (default: sample the policy)")

    add_eval_arguments(
        actions.add_parser(
            "eval",
            help="success per task family on held-out episodes (also `gats-mm eval agent`)",
            **with_example("gats-mm agent eval --episodes-per-family 100 --json agent.json"),
        )
    )

    finder = actions.add_parser(
        "find",
        help="how often the finder marks the named and reference blocks in a folder's recorded frames",
        **with_example("gats-mm agent find --demos data/views"),
    )
    finder.add_argument("--checkpoint", type=Path, default=DEFAULT_AGENT, help=f"agent (default {DEFAULT_AGENT})")
    finder.add_argument("--demos", type=Path, required=True, help="demonstrations or views folder")
    finder.add_argument("--last", type=POSITIVE, default=None, help="only its last episodes (default: all)")
    finder.add_argument("--json", type=Path, default=None, help="also write the result to this JSON file")

    rollout = actions.add_parser(
        "rollout",
        help="run the agent on one instruction and save an animated GIF",
        **with_example('gats-mm agent rollout --instruction "push the red moon to the top left corner" -o rollout.gif'),
    )
    rollout.add_argument("--instruction", required=True, help='e.g. "push the red moon to the top left corner"')
    rollout.add_argument("-o", "--out", type=Path, required=True, help="output GIF")
    rollout.add_argument("--checkpoint", type=Path, default=DEFAULT_AGENT, help=f"agent (default {DEFAULT_AGENT})")
    rollout.add_argument("--guidance", type=NON_NEGATIVE, default=DEFAULT_GUIDANCE, help="λ (default 0.5)")
    rollout.add_argument("--seed", type=COUNT, default=0, help="seed of the scene and the sampled actions (default 0)")
    rollout.add_argument("--argmax", action="store_true", help="take the likeliest bins (default: sample the policy)")
    rollout.add_argument("--scale", type=POSITIVE, default=4, help="upscale each 64 px frame (default 4)")
    rollout.add_argument("--vq", type=Path, default=AGENT_VQ, help=AGENT_VQ_HELP)


def add_eval_parser(evaluate) -> None:
    """``gats-mm eval agent``, beside the other evaluations."""
    parser = evaluate.add_parser(
        "agent",
        help="the agent: success per task family on held-out episodes, with the expert's",
        **with_example("gats-mm eval agent --episodes-per-family 100 --json agent.json"),
    )
    add_eval_arguments(parser)
    parser.set_defaults(
        handler=lambda args: run(argparse.Namespace(**{**vars(args), "command": "agent", "action": "eval"}))
    )


def add_eval_arguments(evaluate) -> None:
    """The flags of ``gats-mm eval agent`` (and its first spelling, ``gats-mm agent eval``)."""
    evaluate.add_argument("--checkpoint", type=Path, default=DEFAULT_AGENT, help=f"agent (default {DEFAULT_AGENT})")
    evaluate.add_argument("--episodes-per-family", type=POSITIVE, default=100, help="episodes per family (default 100)")
    evaluate.add_argument("--guidance", type=NON_NEGATIVE, default=DEFAULT_GUIDANCE, help="λ (default 0.5; 0: none)")
    evaluate.add_argument("--seed", type=COUNT, default=0, help="seed of the held-out episodes (default 0)")
    evaluate.add_argument(
        "--split",
        choices=("val", "test"),
        default="val",
        help="val: the scenes recipes are chosen on (default); test: the sealed set, its own scene every "
        "episode, all 36 combinations (run once per shipped model)",
    )
    evaluate.add_argument("--batch-size", type=POSITIVE, default=25, help="environments stepped together (default 25)")
    evaluate.add_argument("--blocks", type=ranged(int, 1, 8), default=4, help="blocks per scene (default 4)")
    evaluate.add_argument("--no-expert", action="store_true", help="skip the scripted expert's baseline")
    evaluate.add_argument("--argmax", action="store_true", help="take the likeliest bins (default: sample the policy)")
    evaluate.add_argument("--vq", type=Path, default=AGENT_VQ, help=AGENT_VQ_HELP)
    evaluate.add_argument(
        "--mask-effector",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="the finder's marks skip the patches the effector covers (default: as the checkpoint says)",
    )
    evaluate.add_argument("--json", type=Path, default=None, help="also write the result to this JSON file")


def run(args: argparse.Namespace) -> dict | None:
    """Run a parsed agent command; returns what the CLI prints as JSON (eval), else None."""
    if args.command == "train" and args.action == "goal":
        from gats_mm.agent.goal import fit_goal_estimator

        return fit_goal_estimator(
            args.agent, args.demos, args.out, args.starts, args.steps, args.batch_size, args.seed, args.held_out
        )
    if args.command == "train":
        from gats_mm.agent.train import train_agent

        if args.vit_deprecated is not None:
            print("gats-mm train agent: warning: --vit is the old name of --vision; use --vision", file=sys.stderr)
            args.vit = args.vit_deprecated
        from gats_mm.models.presets import preset, sized

        train_agent(
            args.demos,
            args.out,
            args.vit,
            args.steps,
            args.seed,
            args.batch_size,
            args.window,
            args.context,
            lr=args.lr,
            warmup=args.warmup,
            instruction_drop=args.instruction_drop,
            steer_vision=not args.no_vision_steering,
            proprioception=not args.no_proprioception,
            cameras=tuple(args.cameras) if args.cameras else None,
            actor=preset(args.preset, "actor"),
            gats=sized(args.preset, "agent_gats", heads=args.gats_heads),
            val_episodes=args.val_episodes,
            log_every=args.val_every,
            log=args.log,
            resume=args.resume,
            language=args.language,
            init=args.init,
            find_weight=args.find_weight,
            find_goal=args.find_goal,
            find_reference=args.find_reference,
            privileged=tuple(args.privileged),
            privileged_drop=args.privileged_drop,
            perception_split=args.perception_split,
            untold_effector=args.untold_effector,
            find_bins=args.find_bins,
            find_final=args.find_final,
            keypoint=args.keypoint,
            shares=args.shares,
            state_head=args.state_head,
            state_head_steps=args.state_head_steps,
            state_head_only=args.state_head_only,
        )
        print(f"agent saved in {args.out}; log in {args.log}")
        return None
    if args.action == "demos":
        from gats_mm.agent.demos import record

        record(args.out, args.episodes, args.seed, args.blocks, args.workers, vq=args.vq, cameras=tuple(args.cameras))
        print(f"{args.episodes} demonstrations in {args.out}")
        return None
    if args.action == "views":
        from gats_mm.agent.views import record

        record(args.out, args.episodes, args.per_episode, args.seed, args.blocks, args.workers, vq=args.vq,
               cameras=tuple(args.cameras))  # fmt: skip
        print(f"{args.episodes * args.per_episode} views in {args.out}")
        return None
    if args.action == "add-positions":
        from gats_mm.agent.demos import add_positions

        add_positions(args.folder, args.workers)
        print(f"named-block, goal and reference-block positions added to {args.folder}")
        return None
    if args.action == "relabel":
        from gats_mm.agent.dagger import relabel

        relabel(args.checkpoint, args.out, args.episodes, args.seed, args.guidance, args.batch_size, args.blocks,
                args.vq, sample=not args.argmax)  # fmt: skip
        print(f"{args.episodes} relabelled episodes in {args.out}")
        return None
    from gats_mm.agent.policy import Agent

    if args.action == "find":
        from gats_mm.agent.evaluate import finder_hits

        return finder_hits(Agent.from_pretrained(args.checkpoint), args.demos, args.last)
    from gats_mm.models.vq import VQTokenizer

    agent, vq = Agent.from_pretrained(args.checkpoint), VQTokenizer.from_pretrained(args.vq)
    if args.action == "eval":
        from gats_mm.agent.evaluate import evaluate_agent

        if args.mask_effector is not None:
            agent.mask_effector = args.mask_effector
        return evaluate_agent(
            agent,
            vq,
            args.episodes_per_family,
            args.guidance,
            args.seed,
            args.batch_size,
            expert=not args.no_expert,
            blocks=args.blocks,
            sample=not args.argmax,
            split=args.split,
        )
    from gats_mm.agent.rollout import save_rollout

    result = save_rollout(agent, vq, args.instruction, args.out, args.guidance, args.seed, args.scale, not args.argmax)
    print(f"{'success' if result['success'] else 'no success'} after {result['steps']} steps; saved to {args.out}")
    return None
