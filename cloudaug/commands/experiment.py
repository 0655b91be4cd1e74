"""`cloudaug experiment --config FILE [--profile fast|paper] [--set FIELD=VALUE ...]`."""
from __future__ import annotations

from pathlib import Path

import click


@click.command("experiment")
@click.option("--config", "config_file", type=click.Path(path_type=Path), default=None,
              help="Experiment YAML (sections: dataset, experiment), e.g. datasets/paper.yaml.")
@click.option("--profile", type=click.Choice(["fast", "paper"]), default="fast", show_default=True)
@click.option("--cache", type=click.Path(path_type=Path), default=Path("experiment_cache"), show_default=True,
              help="Where every stage keeps its product; a re-run only redoes what changed.")
@click.option("--results", type=click.Path(path_type=Path), default=Path("docs/results"), show_default=True)
@click.option("--only", multiple=True, help="Run only these configurations (repeatable), e.g. --only ours.")
@click.option("--set", "settings", multiple=True, metavar="FIELD=VALUE",
              help="Override a profile setting (repeatable), e.g. --set episodes=null (every start), "
                   "or a dataset field, e.g. --set dataset.clouds.drop_moving=false.")
@click.option("--jobs", type=click.IntRange(min=1), default=1, show_default=True,
              help="Processes that train the models and run the evaluations at once (each with its share of "
                   "the cores); the results are the same for any number.")
@click.option("--quiet", is_flag=True)
def experiment_cmd(config_file, profile, cache, results, only, settings, jobs, quiet):
    """Run the paper's comparison table end to end in the built-in simulator."""
    from cloudaug.config import parse_override
    from cloudaug.experiment import run_experiment

    res = run_experiment(config_file, profile, cache, results, progress=not quiet, configs=list(only) or None,
                         profile_overrides=dict(parse_override(s) for s in settings), jobs=jobs)
    modes = next((list(v) for towns in res["configs"].values() for v in towns.values()), [])
    click.echo(f"{'ratio on lane':32s} per town, {' / '.join(modes)}")
    for c, towns in res["configs"].items():
        click.echo(f"{c:32s} " + "  ".join(f"{t}: " + "/".join(f"{x['mean']:.3f}" for x in v.values())
                                           for t, v in towns.items()))
    click.echo(f"wrote {results / 'experiment.md'} and {results / 'experiment.json'}")
