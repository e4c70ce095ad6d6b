"""`caristudy studio`: serve the caricature studio on this machine."""
from __future__ import annotations

import click

DEFAULT_HOST = "127.0.0.1"  # local by default: the studio reads and writes files
DEFAULT_PORT = 5077


@click.command("studio")
@click.option("--faces", type=click.Path(file_okay=False), default=None,
              help="Folder of OBJ/PLY face meshes in one topology (default: built-in identities).")
@click.option("--population", type=click.Path(file_okay=False), default=None,
              help="Face set the generators use (as [build].population).")
@click.option("--caricatures", type=click.Path(file_okay=False), default=None,
              help="Caricature set for geo and deep (as [build].caricatures).")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="Study TOML to start from: its [build] table gives identities, seed, "
                   "parameters and the render settings a saved preset keeps.")
@click.option("--seed", type=int, default=None, help="Identity sampling seed (default 0).")
@click.option("--identities", type=int, default=None,
              help="Number of built-in identities sampled (default 12, as the study).")
@click.option("--presets", "presets_dir", type=click.Path(file_okay=False), default="studio_presets",
              show_default=True, help="Folder where 'Save as preset' writes <name>.toml.")
@click.option("--host", default=DEFAULT_HOST, show_default=True,
              help="Interface to bind (0.0.0.0 exposes the studio to the network).")
@click.option("--port", type=int, default=DEFAULT_PORT, show_default=True, help="Port (0 = any free one).")
@click.option("--no-warm-up", is_flag=True, help="Do not build every method's model before the first request.")
def studio(faces, population, caricatures, config_path, seed, identities, presets_dir, host, port,
           no_warm_up):
    """Tune the caricature methods on any identity in the browser.

    Pick an identity and a method, move its knobs and see the result beside
    the original in 3D, with its quality flags and offending triangles;
    compare all methods in a grid; "Save as preset" writes a study TOML that
    `caristudy stimuli build --config PRESET --out DIR` builds exactly.
    """
    from werkzeug.serving import make_server

    from caristudy_common.errors import BadInput
    from stimuli.studio.app import create_app

    if not 0 <= port <= 65535:
        raise BadInput(f"--port must be between 0 and 65535, got {port}")
    app = create_app({"FACES": faces, "POPULATION": population, "CARICATURES": caricatures,
                      "CONFIG": config_path, "SEED": seed, "IDENTITIES": identities,
                      "PRESETS_DIR": presets_dir, "WARM_UP": not no_warm_up})
    from caristudy.processes import serve_until_stopped

    def listen():
        try:
            return make_server(host, port, app, threaded=True)
        except OSError as exc:
            raise BadInput(f"cannot listen on {host}:{port} ({exc.strerror or exc})") from None

    def ready(server):
        click.echo(f"caricature studio on http://{host}:{server.server_port}/  (Ctrl+C stops it)")
        if not no_warm_up:
            click.echo("building the face set and every method's model in the background "
                       "(the first result may take a few seconds)")

    # SIGINT (also when inherited as ignored), SIGTERM or SIGHUP, handled from before the port opens
    got = serve_until_stopped(listen, on_ready=ready)
    click.echo(f"studio stopped ({got or 'server ended'})")
