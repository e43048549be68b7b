"""Check democli's Label Studio files with Label Studio's own code (label_studio_sdk).

Run with a Python that has label-studio-sdk installed (never democli's environment):

    python interop/check_labelstudio.py LABELING_CONFIG.xml TASKS_OR_EXPORT.json [...]

Every file after the config is a list of tasks; each task's predictions and annotations
are validated region by region against the config by the SDK's LabelInterface. Exits 1
with the SDK's messages when anything is refused. `make test-interop` runs it on an
`annotate export` of the interop data and on tests/annotate_data/label_studio_export.json.
"""

import json
import sys


def main(argv: list[str]) -> int:
    from label_studio_sdk.label_interface import LabelInterface

    with open(argv[0], encoding="utf-8") as f:
        config = f.read()
    li = LabelInterface(config)
    li.validate()  # raises on a config Label Studio would refuse
    errors, checked = [], 0
    for path in argv[1:]:
        with open(path, encoding="utf-8") as f:
            tasks = json.load(f)
        for task in tasks:
            if "video" not in task["data"]:
                errors.append(f"{path}: task {task.get('id')} has no data.video for the Video tag")
            for kind in ("predictions", "annotations"):
                for item in task.get(kind) or []:
                    if item.get("was_cancelled"):
                        continue
                    problems = li.validate_prediction(item, return_errors=True)
                    checked += 1
                    errors.extend(f"{path}: task {task.get('id')} {kind}: {p}" for p in problems)
    for e in errors:
        print(e)
    print(f"checked {checked} annotations and predictions, {len(errors)} problems")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
