"""Task glue: what a batch is, which loss, which metric. One module per task; the task of each
model is declared where the model is registered (``register_model(name, task=...)``)."""

from types import ModuleType

from ..models.registry import list_models, model_task
from . import classification, detection, partseg

TASKS: dict[str, ModuleType] = {"classification": classification, "partseg": partseg, "detection": detection}
#: The task of each trainable model registered when this package was imported (from the registry).
TASK_OF_MODEL: dict[str, str] = {n: model_task(n) for n in list_models() if model_task(n) is not None}


def task_for(model_name: str) -> tuple[str, ModuleType]:
    """``(task name, task module)`` for a registered model name."""
    name = model_task(model_name) if model_name in list_models() else None
    if name not in TASKS:
        trainable = [n for n in list_models() if model_task(n) in TASKS]
        raise ValueError(f"model {model_name!r} cannot be trained with 'pointenet train' "
                         f"(trainable: {', '.join(trainable)})")
    return name, TASKS[name]
