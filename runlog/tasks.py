"""Planner tasks ⇄ task records: the one conversion between :class:`planner.stl.Task` and
:class:`protocol.records.TaskRecord` (by way of the ``tasks.json`` object of
:func:`planner.evaluation.task_record`, which the planner owns)."""

from __future__ import annotations

from collections.abc import Iterable

from stlfleet.planner.evaluation import task_from_record, task_record
from stlfleet.planner.stl import Task, fig4_group
from stlfleet.protocol.records import TaskRecord

__all__ = ["record_group", "record_of", "records_of", "task_of", "tasks_of"]


def record_of(
    task: Task, robustness: float | None = None, satisfied: bool | None = None
) -> TaskRecord:
    """The record of ``task``, with its score when known."""
    return TaskRecord.from_json(task_record(task, robustness, satisfied), "task", task.label)


def records_of(tasks: Iterable[Task]) -> tuple[TaskRecord, ...]:
    """The unscored records of ``tasks`` (a :class:`~protocol.messages.TaskList` body)."""
    return tuple(record_of(t) for t in tasks)


def task_of(record: TaskRecord) -> Task:
    """The planner task of ``record`` (its score is dropped); ValueError for a task the planner
    refuses (a window that is not 0 ≤ a ≤ b)."""
    return task_from_record(record.to_json())


def tasks_of(records: Iterable[TaskRecord]) -> tuple[Task, ...]:
    return tuple(task_of(r) for r in records)


def record_group(record: TaskRecord, human_body: str = "human") -> str:
    """The Fig. 4 group of a task record (:func:`planner.stl.fig4_group` of its fields)."""
    return fig4_group(
        hard=record.hard, origin=record.origin, body=record.predicate.body, human_body=human_body
    )
