"""``trackerd run -c CONFIG.yaml``: the daemon (what the systemd unit starts).

Exit status: 0 after SIGTERM/SIGINT or at the end of a finite input; 78 for a bad configuration,
calibration or recording (systemd: RestartPreventExitStatus=78); 1 for a runtime failure (missing
GPU without fallback, a port in use, a pipeline stage that died) -- systemd restarts those.
"""
from __future__ import annotations

import logging

log = logging.getLogger("trackerd.run")


def add_arguments(parser) -> None:
    parser.add_argument("-c", "--config", required=True, metavar="CONFIG.yaml",
                        help="the daemon configuration (docs/configuration.md)")
    parser.add_argument("--check", action="store_true",
                        help="validate the configuration, open the calibration / recording and exit "
                             "(no camera is started, no port is bound)")
    from trackerd.outputs.viewer import add_rerun_argument
    add_rerun_argument(parser)     # replaces the configuration's rerun section (e.g. --rerun web)


def run(args) -> int:
    from trackerd.config import build_processing_config, build_tracker_config, load_config
    from trackerd.daemon.rig import build_rig, resolve_body
    from trackerd.daemon.runner import run_pipeline

    if getattr(args, "rerun", None):
        from pathlib import Path

        from trackerd.commands.replay import rerun_doc
        from trackerd.config import config_from_dict, read_config_doc
        doc = read_config_doc(args.config)
        base = doc.get("rerun") if isinstance(doc.get("rerun"), dict) else {}
        keep = {k: base[k] for k in ("memory_limit", "images", "image_every") if k in base}
        doc["rerun"] = {**keep, **rerun_doc(args.rerun, args)}
        cfg = config_from_dict(doc, source=args.config, base_dir=Path(args.config).resolve().parent)
    else:
        cfg = load_config(args.config)
    if args.check:
        rig = build_rig(cfg)
        build_processing_config(cfg)
        build_tracker_config(cfg)
        _, body = resolve_body(cfg, rig.recording)
        print(f"{args.config}: OK -- {len(rig.cameras)} cameras ({', '.join(rig.names)}), {rig.kind}, "
              f"body {body.name}, devices {', '.join(cfg.devices.use)}, ring {cfg.ring_buffer.capacity}/"
              f"{cfg.ring_buffer.policy}, publisher {cfg.publisher.endpoint}")
        return 0
    res = run_pipeline(cfg, viewer_options={"show_swarm": True} if getattr(args, "rerun_swarm", False) else None)
    st = res.stats
    log.info("exit (%s): %d frame sets produced, %d tracked, %d poses published, %d dropped",
             res.reason, st.produced, st.tracked, st.published, st.drops_total)
    if res.reason == "failed":
        log.error("failure: %s", res.failure)
    return res.exit_code
