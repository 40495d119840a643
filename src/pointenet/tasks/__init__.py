"""Task glue: what a batch is, which loss, which metric. One module per task."""

from types import ModuleType

from . import classification, detection, partseg

#: The task of each registered model.
TASK_OF_MODEL = {"pointenet-cls": "classification", "point-nn": "classification",
                 "pointenet-partseg": "partseg", "pointrcnn": "detection"}
TASKS: dict[str, ModuleType] = {"classification": classification, "partseg": partseg, "detection": detection}


def task_for(model_name: str) -> tuple[str, ModuleType]:
    """``(task name, task module)`` for a registered model name."""
    if model_name not in TASK_OF_MODEL:
        raise ValueError(f"model {model_name!r} cannot be trained with 'pointenet train' "
                         f"(trainable: {', '.join(TASK_OF_MODEL)})")
    name = TASK_OF_MODEL[model_name]
    return name, TASKS[name]
