"""`jaxcrash montecarlo`: a Monte Carlo study from a TOML config, chunked, resumable and
optionally spread over several processes (`jaxcrash.studies.montecarlo`; schema:
docs/montecarlo.md).

A run over several processes gives all three of --coordinator, --num-processes and
--process-id; `jax.distributed` is initialised before the config is read, since reading it
builds arrays.
"""

from __future__ import annotations

from jaxcrash._commands.arguments import UsageError, add_config_arguments, whole

HELP = "run a Monte Carlo study from a TOML config (resumable, several processes)"
DESCRIPTION = (
    "Sample speeds, voltages and any parameters as the TOML config says (schema in "
    "docs/montecarlo.md), run them through the batch engine chunk by chunk (every finished "
    "chunk is written atomically) and write samples.parquet, summary.json and plots "
    "into DIR (summary.json last). --resume continues an interrupted run, keeping its "
    "intact chunks; a DIR that holds another run is refused unless --resume or "
    "--overwrite, and one locked by a running study always is."
)


def add_arguments(parser) -> None:
    """--config, --out, --chunk-size, --resume, --overwrite and the multi-process options."""
    add_config_arguments(parser, "the study's config")
    parser.add_argument(
        "--chunk-size",
        metavar="N",
        help="samples per chunk written to disk (rounded up to a multiple of 512; default 4096)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in DIR (its run.json must match: config, chunk size, "
        "versions): keep its intact chunks, recompute missing or damaged ones",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the Monte Carlo run already in DIR (without it, such a DIR is refused)",
    )
    parser.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        help="jax.distributed coordinator (process 0's address) for a run over "
        "several processes or hosts",
    )
    parser.add_argument(
        "--num-processes", metavar="N", help="processes in the run (with --coordinator)"
    )
    parser.add_argument("--process-id", metavar="I", help="this process's index, 0..N-1")


def handle(args) -> int:
    """Check the options, run the study (this process's share of it) and print a summary
    line where the run returns one; exit code 0."""
    from jaxcrash.studies.montecarlo import MonteCarloConfig, run

    chunk = None if args.chunk_size is None else whole("--chunk-size", args.chunk_size, 1)
    process_id, processes, barrier = 0, 1, None
    if args.coordinator or args.num_processes or args.process_id:
        if not (args.coordinator and args.num_processes and args.process_id is not None):
            raise UsageError("--coordinator, --num-processes and --process-id go together")
        processes = whole("--num-processes", args.num_processes, 1)
        process_id = whole("--process-id", args.process_id, 0)
        if process_id >= processes:
            raise UsageError(
                f"--process-id {process_id} is invalid: must be below --num-processes {processes}"
            )
        import jax
        from jax.experimental import multihost_utils

        jax.distributed.initialize(args.coordinator, num_processes=processes, process_id=process_id)

        def barrier():
            multihost_utils.sync_global_devices("jaxcrash montecarlo: every chunk written")

    config = MonteCarloConfig.from_file(args.config)  # after jax.distributed: it builds arrays
    summary = run(
        config,
        args.out,
        chunk_size=chunk,
        resume=args.resume,
        overwrite=args.overwrite,
        process_id=process_id,
        num_processes=processes,
        barrier=barrier,
        group=args.coordinator,
    )
    if summary is not None:
        print(
            f"jaxcrash montecarlo: {summary['done']:,} samples done, {summary['failed']:,} "
            f"failed, in {summary['wall_time_s']:.1f} s; results in {args.out} "
            "(samples.parquet, summary.json, plots)"
        )
    return 0
