"""Rendering on a Dask cluster: the passes of one image, or the frames of a sequence
(:func:`mi_heightfield.frames.render_frames`), spread over the cluster's workers.

Dask schedules, reruns the tasks of workers that die and carries the results; this module
adds what rendering needs on top. :func:`connect` opens a client of a new local cluster or
of a running one. :func:`map_unordered` runs tasks and yields their results as they
finish, without ever waiting for a cluster that has lost its workers, and stops at the
first task that fails with that task's own error. :func:`render` renders an image in
passes, each ``(seed, spp)`` pass one task, on workers that load the scene from its file
(:mod:`mi_heightfield.worker`) and say with each pass how many samples its sampler
rendered, the pass's weight; the client adds the passes in seed order and saves a
checkpoint after each (:mod:`mi_heightfield.checkpoint`), so the image has the bits of the
one-process ``render_in_passes`` and an interrupted render can be resumed.

Only this module imports ``distributed`` (the optional extra ``distributed``); rendering
in one process never imports it.
"""

import itertools
import logging
import multiprocessing.forkserver
import os
import re
import signal
import threading
import time
import uuid
from concurrent.futures import CancelledError
from contextlib import ExitStack, contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path

try:  # the extra, named where it is missing (the command had said "No module named 'dask'")
    import dask
    import distributed
    import distributed.utils
except ImportError as error:
    raise ImportError(f"rendering on a Dask cluster (--workers, --scheduler, a client) needs "
                      f"the optional package distributed ({error}); install it with pip "
                      f"install 'mi-heightfield[distributed]'") from None

from . import checkpoint, worker
from .progress import reporting


class ClusterLost(ConnectionError):
    """The cluster went away while tasks were running: its scheduler, or every worker."""


class SchedulerLost(ClusterLost):
    """The client's connection to the Dask scheduler closed while tasks were running."""


class WorkersLost(ClusterLost):
    """The cluster has had no workers for :data:`WORKERLESS_SECONDS`."""


POLL_SECONDS = 1.0        # how often a wait checks that the cluster still has workers
#: Tasks kept on the cluster per worker thread (running or queued behind it); the others
#: wait in the client, so that a render of thousands of passes neither makes every wait
#: scan them all nor leaves them to cancel when it stops.
QUEUED_PER_THREAD = 2
WORKERLESS_SECONDS = 60   # a cluster without workers for this long ends the wait
SCHEDULER_SECONDS = 60    # a scheduler that has not answered a call for this long is lost


class DrJitThreads(distributed.WorkerPlugin):
    """Each worker's Dr.Jit thread pool: ``count`` threads, so that the processes of a
    local cluster share the machine's cores instead of each starting one per core."""

    def __init__(self, count):
        self.count = count

    def setup(self, worker):
        import drjit as dr
        dr.set_thread_count(self.count)


@contextmanager
def _workers_ignoring_interrupts():
    """Worker processes started in the block ignore SIGINT, and this process does not.

    A terminal's Ctrl-C reaches the whole foreground process group, and a local cluster's
    workers would each print a traceback for it, while this process, the client, handles it
    (it keeps the checkpoint and shuts the workers down). The workers are forked from
    Python's fork server (Dask's ``forkserver`` method), which is started here with SIGINT
    ignored: a child keeps that disposition across ``exec`` and the server hands it to every
    process it forks, so a worker that a nanny starts again later ignores Ctrl-C too, and the
    client can be interrupted while its cluster starts (with SIGINT ignored in the client
    until the workers were up, a Ctrl-C then was lost; now only one within the milliseconds
    the server takes to start is). Outside the main thread, which alone may set handlers,
    the server starts with the process's own disposition.
    """
    with dask.config.set({'distributed.worker.multiprocessing-method': 'forkserver'}):
        distributed.utils.get_mp_context()  # Dask's imports preloaded in the server
        if threading.current_thread() is threading.main_thread():
            handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
            try:
                multiprocessing.forkserver.ensure_running()
            finally:
                signal.signal(signal.SIGINT, handler)
        yield


#: The loggers a local cluster's teardown writes to when tasks are cut short.
TEARDOWN_LOGGERS = ('distributed', 'asyncio')


def _teardown_loggers():
    """:data:`TEARDOWN_LOGGERS` and every child logger they have so far."""
    names = set(TEARDOWN_LOGGERS) | {name for name in logging.Logger.manager.loggerDict
                                     if name.split('.')[0] in TEARDOWN_LOGGERS}
    return [logging.getLogger(name) for name in sorted(names)]


@contextmanager
def _teardown_logs():
    """The loggers' levels restored at the block's end, after :func:`_silence_teardown`
    may have raised them."""
    levels = [(logger, logger.level) for logger in _teardown_loggers()]
    try:
        yield
    finally:
        for logger, level in levels:
            logger.setLevel(level)


def _silence_teardown():
    """Silence the teardown's loggers: a local cluster shut down in the middle of its work
    (Ctrl-C, a task's error) makes its scheduler log tracebacks about the tasks and
    connections cut short, which say nothing the error itself does not."""
    for logger in _teardown_loggers():
        logger.setLevel(logging.CRITICAL + 1)


@contextmanager
def _interrupts_held():
    """A Ctrl-C in the block raised as ``KeyboardInterrupt`` at its end, not inside it.

    A local cluster interrupted while it starts tears down its half-started workers and
    nannies with a page of tracebacks (a nanny's worker forked after its queues closed, a
    spec's assertion on a worker still starting); held back for the second or so that
    starting takes, the interrupt stops a cluster that is up, quietly. A second Ctrl-C is
    raised at once (a start-up that hangs). Where Python's own handler is not in place
    (SIGINT ignored in a background job, a handler of the application's) or outside the
    main thread, nothing changes.
    """
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield
        return
    received = []

    def hold(*_):
        if received:  # a second Ctrl-C: a start-up that hangs can still be left
            raise KeyboardInterrupt
        received.append(True)

    signal.signal(signal.SIGINT, hold)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if received:
        raise KeyboardInterrupt


@contextmanager
def _local_cluster(workers, threads):
    """A client of a new local cluster of ``workers`` processes (see :func:`connect`), both
    closed when the block ends, quietly if it ends by an exception (Ctrl-C included)."""
    with ExitStack() as stack:
        stack.enter_context(_workers_ignoring_interrupts())
        stack.enter_context(_teardown_logs())
        try:
            with _interrupts_held():
                cluster = stack.enter_context(distributed.LocalCluster(
                    n_workers=workers, threads_per_worker=1, processes=True,
                    dashboard_address=':0', silence_logs=logging.CRITICAL))
                client = stack.enter_context(distributed.Client(cluster))
            client.register_plugin(DrJitThreads(threads or max(1, (os.cpu_count() or 1)
                                                                // workers)))
            yield client
        except BaseException:
            _silence_teardown()
            raise


@contextmanager
def connect(workers=None, scheduler=None, connect_timeout=10.0, threads=None):
    """A Dask client, closed when the block ends: of a new local cluster of ``workers``
    processes (one task at a time each, with ``threads`` Dr.Jit threads: by default the
    machine's cores shared between them; shut down at the end; they ignore Ctrl-C, which
    the client handles), or of the running cluster
    whose scheduler is at ``scheduler`` (e.g. ``tcp://10.0.0.1:8786``), which must answer
    and have a worker within ``connect_timeout`` seconds. Errors name the argument at
    fault as the command line spells it."""
    if (workers is None) == (scheduler is None):
        raise ValueError("give one of --workers and --scheduler")
    if scheduler is None:
        if workers < 1:
            raise ValueError(f"--workers must be at least 1, got {workers}")
        with _local_cluster(workers, threads) as client:
            yield client
        return
    client = _client_of(scheduler, connect_timeout)
    with _teardown_logs(), client:
        try:
            client.wait_for_workers(1, timeout=connect_timeout)
        except TimeoutError:
            raise ConnectionError(f"--scheduler {scheduler}: the cluster has no workers "
                                  f"(start them with 'dask worker {scheduler}')") from None
        _warn_of_threaded_workers(client, scheduler)
        try:
            yield client
        except BaseException:  # a lost scheduler: the client logs its connection's end
            _silence_teardown()
            raise


def _warn_of_threaded_workers(client, scheduler):
    """Log a warning for workers of several threads: a worker process renders one task at a
    time (:data:`mi_heightfield.worker.RENDERING`), while Dask counts its threads as slots
    and queues as many tasks there, which then wait while other workers may be idle."""
    threaded = sorted(f"{address} ({count})" for address, count in client.nthreads().items()
                      if count > 1)
    if threaded:
        logging.getLogger(__name__).warning(
            f"Dask workers of several threads ({', '.join(threaded)}) render one pass at a "
            f"time each, while Dask queues one per thread there: start one worker process "
            f"per machine with one thread ('dask worker {scheduler} --nworkers 1 "
            f"--nthreads 1'); Dr.Jit's own threads use the cores")


#: The protocols of a Dask scheduler's address (``tcp://host:port``, ...).
SCHEDULER_PROTOCOLS = ('tcp://', 'tls://', 'inproc://', 'ucx://', 'ws://', 'wss://')


def _check_address(scheduler, fault):
    """Refuse ``scheduler`` unless it reads as a Dask scheduler's address, before any
    client is made: Dask would wait the whole timeout for an unknown protocol, and a
    client that failed on a malformed one ("foo", a host without its port) left the next
    client of the process without its own timeout."""
    hint = "give tcp://HOST:PORT, the address 'dask scheduler' prints"
    if '://' in scheduler and not scheduler.startswith(SCHEDULER_PROTOCOLS):
        raise ConnectionError(f"{fault}: not a Dask scheduler's address; {hint}")
    try:
        protocol, location = distributed.comm.parse_address(scheduler)
        if protocol in ('tcp', 'tls', 'ws', 'wss'):
            distributed.comm.parse_host_port(location)
    except ValueError as error:
        raise ConnectionError(f"{fault}: not a Dask scheduler's address ({error}); "
                              f"{hint}") from None


def _client_of(scheduler, connect_timeout):
    """A client of the scheduler at ``scheduler``, or ``ConnectionError`` within
    ``connect_timeout`` seconds. Dask's own timeout covers the connection, not the
    handshake after it: an address that answers in another protocol (a scheduler's HTTP
    dashboard, a web server) had kept the command waiting without end. The client is
    started in a thread of its own, which is left behind if it does not answer (and closes
    the client if it connects after all)."""
    fault = f"--scheduler {scheduler}"
    _check_address(scheduler, fault)
    outcome, lock = {}, threading.Lock()

    def start():
        try:
            client = distributed.Client(scheduler, timeout=connect_timeout)
        except BaseException as error:  # handed to the caller
            outcome['error'] = error
            return
        with lock:
            if 'abandoned' in outcome:  # the caller gave up meanwhile
                client.close()
            else:
                outcome['client'] = client

    starting = threading.Thread(target=start, name='dask-connect', daemon=True)
    starting.start()
    starting.join(connect_timeout + POLL_SECONDS)
    with lock:
        if 'client' in outcome:
            return outcome['client']
        outcome['abandoned'] = True
    error = outcome.get('error')
    if error is not None and not isinstance(error, (OSError, TimeoutError, ValueError)):
        raise error
    reason = f": {error}" if error is not None else (
        " (something answered there, but not as a Dask scheduler: is it the dashboard's "
        "port?)")
    raise ConnectionError(f"{fault}: no Dask scheduler answered within {connect_timeout:g} "
                          f"s (--connect-timeout){reason}") from None


def map_unordered(client, function, tasks):
    """Run ``function(*args)`` on the cluster for each ``(key, args)`` of ``tasks`` and
    yield ``(key, result)`` as each finishes (earlier tasks first in the queue).

    A task that raises stops the iteration with its exception, as raised on the worker.
    A cluster left without workers for :data:`WORKERLESS_SECONDS` stops it with
    :class:`WorkersLost`, a lost scheduler, or one that has not answered a call for
    :data:`SCHEDULER_SECONDS`, with :class:`SchedulerLost` (both say how many tasks were
    left). However the iteration ends, the tasks still running are cancelled.
    A result is released on the cluster once it has been fetched, so finished tasks hold
    no worker memory and a worker that dies later loses nothing to compute again; one
    whose worker dies before it is fetched is waited for in the loop (Dask computes it
    again), never in a call that could outlast the cluster: each fetch is given a time,
    :data:`POLL_SECONDS` at first and twice the last for each fetch of the same result
    that did not end, so that a result slower to move than a poll (a large image over a
    slow network) is fetched in the end. At most
    :data:`QUEUED_PER_THREAD` tasks per worker thread are on the cluster at a time (its
    threads counted anew as tasks finish, so workers that join get work); the others are
    submitted as those finish.
    """
    token = uuid.uuid4().hex[:8]
    tasks = list(tasks)
    waiting = iter(enumerate(tasks))
    futures = {}  # submitted, not yet yielded: future -> key
    fetch_seconds = {}  # future -> the time given to its next fetch, after one that failed
    yielded = 0

    @contextmanager
    def scheduler_calls():
        # Any call to the scheduler (the threads counted, a wait) fails with the socket's
        # own error once the scheduler is gone: named as such, with the work left.
        left = f"{len(tasks) - yielded} of {len(tasks)} tasks not done"
        try:
            yield
        except WorkersLost:
            raise
        except SchedulerLost as error:  # a result that could not be fetched (_result)
            raise SchedulerLost(f"{error}; {left}") from None
        except (OSError, CancelledError) as error:
            raise SchedulerLost(f"the Dask scheduler was lost ({_reason(error)}); {left}") \
                from None

    def submit():
        # Enough tasks on the cluster to keep its threads busy, as many as it has now.
        room = QUEUED_PER_THREAD * max(1, sum(_answer(client.nthreads).values())) - len(futures)
        for index, (key, args) in itertools.islice(waiting, max(0, room)):
            futures[client.submit(function, *args, key=f'{function.__name__}-{key}-{token}',
                                  priority=-index, pure=False)] = key

    try:
        with scheduler_calls():
            submit()
        workerless_since = None
        while futures:
            with scheduler_calls():
                try:
                    done, _ = distributed.wait(list(futures), timeout=POLL_SECONDS,
                                               return_when='FIRST_COMPLETED')
                except TimeoutError:
                    done = set()
                finished = []
                for future in done:
                    seconds = fetch_seconds.get(future, POLL_SECONDS)
                    result = _result(future, seconds)
                    if result is _LOST:  # its worker died after finishing it (Dask
                        # computes it again, and it is waited for again), or it is slow
                        fetch_seconds[future] = 2 * seconds
                        continue
                    fetch_seconds.pop(future, None)
                    future.release()
                    finished.append((futures.pop(future), result))
                submit()  # before the caller's work on the results (a checkpoint, say)
                has_workers = bool(_answer(client.nthreads))
            for key, result in finished:
                yielded += 1
                yield key, result
            if has_workers:
                workerless_since = None
            elif workerless_since is None:
                workerless_since = time.monotonic()
            elif time.monotonic() - workerless_since > WORKERLESS_SECONDS:
                raise WorkersLost(f"the Dask cluster has had no workers for "
                                  f"{WORKERLESS_SECONDS} s; {len(tasks) - yielded} of "
                                  f"{len(tasks)} tasks not done")
    finally:
        with suppress(OSError, CancelledError):  # a scheduler gone takes its tasks along
            client.cancel(list(futures))


def _answer(call, *args):
    """``call(*args)``, a call of a Dask client that the scheduler answers, or
    :class:`SchedulerLost` if it does not answer within :data:`SCHEDULER_SECONDS`: a
    scheduler that stopped (Ctrl-Z in its terminal) or hangs keeps its connection open,
    and such a call had waited for it for ever."""
    try:
        return call(*args, callback_timeout=SCHEDULER_SECONDS)
    except TimeoutError:
        raise SchedulerLost(f"the Dask scheduler has not answered for {SCHEDULER_SECONDS} "
                            f"s") from None


def workers_variants(client):
    """The Mitsuba variants the workers of ``client`` render in, sorted (one, on a cluster
    whose workers were started alike)."""
    return sorted(set(_answer(client.run, worker.variant).values()))


def _reason(error):
    """The first line of ``error``'s message (Dask's cancellations list every task)."""
    lines = str(error).strip().splitlines()
    return lines[0].rstrip(':') if lines else type(error).__name__


_LOST = object()  # a finished task's result that its worker took with it
#: Added to the exception of a task that failed for want of a file: where it was raised,
#: and what such a process needs that the client's may have.
WORKER_NOTE = ("raised on a Dask worker, which reads the scene file and every file it names "
               "at the paths the client gives")
#: What the message of an error for want of a file says (Mitsuba's, the package's, the OS's).
FILE_PROBLEM = re.compile(r"does not exist|no such file|file not found|cannot read|"
                          r"permission denied|in none of the folders", re.IGNORECASE)


def _result(future, seconds):
    """The result of the finished ``future``, its task's exception raised here, a
    ``RuntimeError`` if Dask gave up on it (cancelled, e.g. the scheduler was lost), or
    ``_LOST`` if it cannot be fetched within ``seconds`` (its worker died, or the result
    takes longer to move)."""
    if future.status == 'lost':
        return _LOST
    if future.status == 'error':
        error = future.exception()
        if FILE_PROBLEM.search(str(error)):
            error.add_note(WORKER_NOTE)
        raise error
    if future.status != 'finished':
        raise RuntimeError(f"task {future.key} was {future.status} by the Dask cluster")
    try:
        return future.result(timeout=seconds)
    except TimeoutError:
        return _LOST
    except (OSError, CancelledError) as error:  # the connection to the scheduler closed
        raise SchedulerLost(f"the Dask scheduler was lost ({_reason(error)})") from None


@dataclass
class ClusterRender:
    """The image of :func:`render` and where it came from."""
    image: object        # mi.TensorXf (height, width, channels)
    spp: int             # samples per pixel rendered (the sampler's rounding of each pass's)
    channels: tuple      # the integrator's AOV channel names (empty for plain RGB)
    rendered: dict       # seed -> the id of the worker process that rendered it, this run
    resumed: list        # seeds taken from the checkpoint
    seconds: float


def render(client, scene, spp, pass_spp=16, defines=(), checkpoint_file=None, resume=False,
           report=None):
    """Render the scene file ``scene`` (``defines``: its ``<default>`` values as
    ``(name, value)`` pairs or a dict) with ``spp`` samples per pixel in passes of
    ``pass_spp`` on the Dask cluster of ``client``; the image equals the one
    :func:`~mi_heightfield.progress.render_in_passes` renders in one process (bit for
    bit where that is itself deterministic, e.g. with a ``box`` film filter).

    The scene file must be readable at the same path on every worker. With
    ``checkpoint_file``, the state is saved there after every pass; ``resume`` continues
    from it if it exists (it is kept: remove it once the image is safe).
    ``report(passes done, passes, elapsed seconds)`` is called after every pass; by
    default a :class:`~mi_heightfield.progress.ProgressBar` of passes. Each pass is
    weighted by the samples the workers' sampler rendered, which come back with it, as in
    one process (:func:`~mi_heightfield.progress.rendered_spp`).
    """
    path, defines = worker.scene_source(scene, defines)
    arguments = checkpoint.RenderArguments.of(path, defines, spp, pass_spp)
    if resume and checkpoint_file and Path(checkpoint_file).exists():
        collector = checkpoint.load(checkpoint_file, arguments)
    else:
        collector = checkpoint.PassCollector(arguments)
    # A resumed render's workers are asked their variant before any pass is rendered.
    for variant in workers_variants(client) if collector.seeds else ():
        collector.check_variant(variant, f"the workers resuming {arguments.describe()} "
                                         f"render in")
    # The workers render with the client's versions (worker.check_software); the passes
    # of a checkpoint, with those it was saved with.
    software = worker.software()
    if collector.seeds and collector.software not in (None, software):
        raise worker.SoftwareDiffers(
            f"the checkpoint {checkpoint_file} holds passes of {arguments.describe()} "
            f"rendered with {worker.listed(collector.software)}, this render has "
            f"{worker.listed(software)}: its passes would average with theirs unseen; "
            f"resume with the checkpoint's versions, or remove it to render again")
    collector.software = software
    total = len(arguments.plan())
    resumed, rendered, start = collector.seeds, {}, time.perf_counter()
    counts = tuple(sorted({count for _, count in arguments.plan()}))
    tasks = [(seed, (path, defines, arguments.digest, seed, count, counts, software))
             for seed, count in collector.missing()]
    with reporting(report, total, 'pass', done=len(resumed)) as report:
        report(len(resumed), total, 0.0)
        for seed, (image, count, channels, variant, pid) in map_unordered(
                client, worker.render_pass, tasks):
            if collector.add(seed, image, count, channels, variant):
                rendered[seed] = pid
                if checkpoint_file:
                    checkpoint.save(collector, checkpoint_file)
            report(len(collector.seeds), total, time.perf_counter() - start)
    return ClusterRender(collector.mean(), collector.spp, collector.channels, rendered,
                         resumed, time.perf_counter() - start)
