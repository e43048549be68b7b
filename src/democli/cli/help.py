"""What every command's --help ends with: its exit codes and one or two examples; and the order
in which `democli --help` lists the commands (the pipeline's, then the tools around it)."""

from __future__ import annotations

# Stages first, in the order `make dataset` runs them; then looking, lineage, rules, the rest.
ORDER = (
    "validate",
    "clean",
    "trim",
    "dedup",
    "merge",
    "filter",
    "split",
    "normalize",
    "export",
    "status",
    "info",
    "show",
    "report",
    "summary",
    "log",
    "diff",
    "verify",
    "rules",
    "contract",
    "probe",
    "annotate",
    "append",
    "synth",
)

STAGE_EXIT = (
    "Exit codes:\n  0  done (with -o: OUT is complete, whatever was found)\n"
    "  1  without -o: a finding reached --fail-on\n  2  usage or input error"
)
PLAIN_EXIT = "Exit codes:\n  0  done\n  2  usage or input error"

# command path -> (exit codes, examples)
HELP: dict[str, tuple[str, tuple[str, ...]]] = {
    "validate": (
        STAGE_EXIT,
        (
            "democli validate ./data --contract contracts/tabletop-pick-place.yaml",
            "democli validate ./data -o build/01-validate --report-file build/01-validate.txt",
        ),
    ),
    "clean": (
        STAGE_EXIT,
        ("democli clean build/01-validate -o build/02-clean", "democli clean build/01-validate --statistics"),
    ),
    "dedup": (
        STAGE_EXIT,
        ("democli dedup build/02-clean -o build/03-dedup", "democli dedup new_batch/ --against build/06-normalize"),
    ),
    "trim": (
        STAGE_EXIT,
        ("democli trim build/02-clean -o build/02-trim", "democli trim build/02-clean --inside --keep-pause 0.5"),
    ),
    "merge": (
        STAGE_EXIT,
        ("democli merge lab_a/06-normalize lab_b/06-normalize -o build/merged --names lab_a,lab_b",),
    ),
    "filter": (STAGE_EXIT, ("democli filter build/03-dedup -o build/04-filter --drop-bottom 0.2",)),
    "split": (STAGE_EXIT, ("democli split build/04-filter -o build/05-split",)),
    "normalize": (STAGE_EXIT, ("democli normalize build/05-split -o build/06-normalize",)),
    "export": (
        "Exit codes:\n  0  OUT is complete\n  1  --verify: the consumer read values unlike the source\n"
        "  2  usage or input error (an episode off the export clock past --max-refused, OUT exists, ...)",
        (
            "democli export build/06-normalize --to lerobot -o build/07-export-lerobot",
            "democli export build/06-normalize --to rlds -o build/07-export-rlds --verify",
        ),
    ),
    "probe": (STAGE_EXIT, ("democli probe build/06-normalize",)),
    "append": (STAGE_EXIT, ("democli append build/06-normalize new_batch/ -o build/06-appended",)),
    "status": (PLAIN_EXIT, ("democli status build", "make dataset   # prints democli status build first")),
    "info": (PLAIN_EXIT, ("democli info build/06-normalize", "democli info build/06-normalize --episodes")),
    "show": (
        PLAIN_EXIT,
        ("democli show build/06-normalize --list", "democli show build/06-normalize episode_000000 -o ep.png"),
    ),
    "report": (
        PLAIN_EXIT,
        ("democli report build/06-normalize -o report.html", "democli report build/06-normalize --report-format json"),
    ),
    "summary": (PLAIN_EXIT, ("democli summary build/06-normalize",)),
    "log": (
        "Exit codes:\n  0  every parent is there, unchanged since its child was made\n"
        "  1  a parent is missing or was rewritten after its child was made\n  2  usage or input error",
        ("democli log build/06-normalize",),
    ),
    "diff": (PLAIN_EXIT, ("democli diff build/01-validate build/06-normalize",)),
    "verify": (
        "Exit codes:\n  0  every hash matches\n  1  something differs\n  2  usage or input error",
        ("democli verify build/06-normalize",),
    ),
    "rules": (PLAIN_EXIT, ("democli rules", "democli rules V103")),
    "contract check": (PLAIN_EXIT, ("democli contract check contracts/tabletop-pick-place.yaml",)),
    "contract infer": (PLAIN_EXIT, ("democli contract infer ./data > my-contract.yaml",)),
    "annotate auto": (STAGE_EXIT, ("democli annotate auto build/06-normalize -o build/06-annotated",)),
    "annotate export": (
        PLAIN_EXIT,
        ("democli annotate export build/06-annotated --label-studio -o label-studio/",),
    ),
    "annotate import": (
        PLAIN_EXIT,
        ("democli annotate import build/06-annotated export.json -o build/06-labelled --adjudicator NAME",),
    ),
    "annotate agreement": (
        "Exit codes:\n  0  agreement at or above --min-agreement\n  1  below it\n  2  usage or input error",
        ("democli annotate agreement build/06-annotated --min-agreement 0.8",),
    ),
    "synth": (PLAIN_EXIT, ("democli synth build/00-sample --episodes 40",)),
}


# democli --help: the stages in the order make dataset runs them, the exit codes every command shares
ROOT_EPILOG = (
    "\b\nThe stages, in pipeline order (with -o, each writes the next version folder):\n"
    "  validate -> clean [-> trim] -> dedup [-> merge] -> filter -> split -> normalize -> export\n"
    "make dataset runs those not in brackets; democli status BUILD says which a rerun would redo.\n\n"
    "\b\nExit codes (each command's --help has its own):\n  0  done\n"
    "  1  found something: a finding at --fail-on without -o, a hash that differs (verify), ...\n"
    "  2  usage or input error\n\n"
    "\b\nExamples:\n  democli validate ./data --contract my-contract.yaml\n  democli COMMAND --help"
)


def epilog(path: str, stage_like: bool = False) -> str:
    """The --help epilog of a command: exit codes, then examples, each kept on its own line."""
    codes, examples = HELP.get(path, (STAGE_EXIT if stage_like else PLAIN_EXIT, ()))
    text = "\b\n" + codes
    if examples:
        text += "\n\n\b\nExamples:\n" + "\n".join(f"  {e}" for e in examples)
    return text
