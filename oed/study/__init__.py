"""Studies: a case swept over many values, run as tasks on Dask, gathered into one table (docs/studies.md).

The data flows through the modules in this order:

- `spec`: the study file (base cases, command, axes), checked before anything runs;
- `fields`: dotted names (`design.vehicle.max_speed`, `len(sensors)`) that address a case's fields;
- `tasks`: `expand` turns a study into tasks, each a complete case file that its command could run alone,
  `validate_tasks` checks every one as the command would before solving, `execute_task` runs one through
  `oed.api` on a worker and returns a `TaskOutcome` (the summary and the small result files);
- `commands`: how each `oed` command a study can run checks and runs a task (one entry in `COMMANDS`);
- `cluster`: the Dask client, of a local cluster or an existing scheduler (`client(workers=, scheduler=)`);
- `store`: each task's folder, written as the task finishes, with the checksums `--resume` verifies;
- `runner`: `run_study`, the whole study into one locked run folder;
- `report`: study.json, study.csv, study.md and the plot;
- `cli`: `oed study`.
"""

from oed.study.cluster import WORKER_ENV, client
from oed.study.commands import COMMANDS, Command
from oed.study.fields import parse_name, set_field
from oed.study.report import markdown_table, plot_study, table_json, write_table
from oed.study.runner import StudyResult, run_study
from oed.study.spec import Axis, Study, load_study
from oed.study.store import completed_row, store_result
from oed.study.tasks import Task, TaskInputError, TaskOutcome, execute_task, expand, validate_tasks

__all__ = ["Axis", "COMMANDS", "Command", "Study", "StudyResult", "Task", "TaskInputError", "TaskOutcome",
           "WORKER_ENV", "client", "completed_row", "execute_task", "expand", "load_study", "markdown_table",
           "parse_name", "plot_study", "run_study", "set_field", "store_result", "table_json", "validate_tasks",
           "write_table"]
