"""``python -m jaxbroncho.viewer [--case NAME] [--task T] [--port 8080] [--play FILE]``.

Serves the viewer on http://HOST:PORT (default 127.0.0.1:8080): the airway,
the robot and its camera, driven by buttons and keys (``docs/viewer.md``).
The first start of a case bakes its airway and meshes its wall (minutes,
then cached); every start compiles the env's reset and step (a minute or
two on two cores) before it serves, so that the first action is as fast as
the rest.

Bad input stops it before any of that with one line on stderr and exit
status 2: an unknown case or task, a port that is taken or out of range,
and a ``--play`` file that is not a recording.
"""

from __future__ import annotations

import argparse
import errno
import socket
import sys
import time

from jaxbroncho.airways import CASES
from jaxbroncho.airways.config import is_case_file


def check_port(host: str, port: int) -> None:
    """``ValueError`` (one line) unless ``port`` on ``host`` can be bound now.

    viser moves on to the next free port by itself when the one asked for is
    taken; a viewer that answers on another port than the one typed would
    look like no viewer at all, so we refuse instead.
    """
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"--port {port!r}: use a port number in [0, 65535] (0: any free port)")
    if port == 0:
        return
    probe = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    try:
        probe.bind((host, port))
    except OSError as err:
        if err.errno in (errno.EADDRINUSE, errno.EACCES):
            why = "is in use" if err.errno == errno.EADDRINUSE else "needs privileges"
            raise ValueError(f"port {port} on {host} {why}; choose another with --port") from None
        raise ValueError(f"cannot listen on {host}:{port}: {err.strerror}") from None
    finally:
        probe.close()


def parse(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m jaxbroncho.viewer",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="default",
                    help=f"airway case: {', '.join(CASES)}, or an imported case file (.npz)")
    ap.add_argument("--task", default="UL5", help="UL5, UR5, LL5 or LOBE:GEN[:RULE]")
    ap.add_argument("--port", type=int, default=8080, help="0: any free port")
    ap.add_argument("--host", default="127.0.0.1",
                    help="address to listen on (0.0.0.0: every interface)")
    ap.add_argument("--seed", type=int, default=0, help="the first episode's reset seed")
    ap.add_argument("--play", default=None, metavar="FILE", help="a recording to play back")
    ap.add_argument("--recording", default="recording.npz", metavar="FILE",
                    help="the default file of the Save and Load buttons")
    ap.add_argument("--mesh-factor", type=int, default=4, choices=(2, 4),
                    help="wall mesh spacing in fine grid cells (4: 1 mm)")
    ap.add_argument("--image-size", type=int, default=64, help="camera pixels (the env's 64)")
    return ap.parse_args(argv)


def validate(args):
    """Check the arguments before anything is built; returns (env config, recording or
    None). ``ValueError`` with one line for bad input."""
    from jaxbroncho.env import RANDOM, EnvConfig
    from jaxbroncho.viewer.recording import Recording

    if not is_case_file(args.case) and args.case not in CASES:
        raise ValueError(f"unknown case {args.case!r}; known cases: {', '.join(CASES)}, "
                         "or the path of an imported case file (.npz)")
    if args.task == RANDOM:
        raise ValueError("--task random draws a target per reset; name one task "
                         "(UL5, UR5, LL5 or LOBE:GEN[:RULE])")
    if args.seed < 0:
        raise ValueError(f"--seed {args.seed}: use a seed >= 0")
    try:
        cfg = EnvConfig(case=args.case, task=args.task, image_size=args.image_size)
    except ValueError as err:
        raise ValueError(f"--task/--image-size: {err}") from None
    check_port(args.host, args.port)
    rec = Recording.load(args.play) if args.play else None
    if rec is not None and rec.meta["case"] != args.case:
        raise ValueError(f"--play {args.play!r} was recorded in case {rec.meta['case']!r}; "
                         f"start the viewer with --case {rec.meta['case']}")
    return cfg, rec


def start(env, wall, args, rec=None, progress: bool = True):
    """Compile the session and start the server; returns (server, app).

    wall: the airway wall mesh (``app.surface_mesh``) or None.
    """
    import viser

    from jaxbroncho.viewer.app import ViewerApp
    from jaxbroncho.viewer.session import Session

    t0 = time.perf_counter()
    session = Session(env, seed=args.seed)
    session.warm()
    if progress:
        print(f"viewer: compiled the env's reset and step ({time.perf_counter() - t0:.0f} s)",
              file=sys.stderr)
    check_port(args.host, args.port)  # again: it may have been taken meanwhile
    server = viser.ViserServer(host=args.host, port=args.port, verbose=False)
    if args.port and server.get_port() != args.port:
        server.stop()
        raise ValueError(f"port {args.port} on {args.host} was taken while the viewer "
                         "started; choose another with --port")
    app = ViewerApp(server, session, wall, recording=args.recording)
    if rec is not None:
        app.file_input.value = args.play
        app.load(args.play)
    return server, app


def main(argv=None) -> None:
    args = parse(argv)
    try:
        import viser  # noqa: F401
    except ImportError:
        print("viewer: needs viser: pip install -e '.[viewer]' (scripts/setup.sh installs it)",
              file=sys.stderr)
        raise SystemExit(2) from None
    try:
        cfg, rec = validate(args)
    except ValueError as err:
        print(f"viewer: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    from jaxbroncho.agents.pipeline import use_compilation_cache
    from jaxbroncho.airways import build_airway
    from jaxbroncho.env import BronchoEnv
    from jaxbroncho.viewer.app import surface_mesh

    use_compilation_cache()
    airway = build_airway(cfg.case)
    # The mesh first: its SDF sampling's buffers are free again before the env
    # builds its fields, so that it does not add to the env's own peak.
    wall = surface_mesh(airway, args.mesh_factor)
    env = BronchoEnv(cfg, airway=airway)
    try:
        server, app = start(env, wall, args, rec)
    except ValueError as err:
        print(f"viewer: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    print(f"viewer: http://{args.host}:{server.get_port()} (Ctrl-C stops it)", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        server.stop()


if __name__ == "__main__":
    main()
