"""`covfleet replay RUN.mcap --view`: the replayed messages also go to a LiveView in this process,
drawn with the region and robots the recording itself carries (its covfleet.lab metadata or
attached lab file), else the --config lab file."""
from __future__ import annotations

import sys


def start_replay_view(args, run_file, lab, replayer):
    from common.errors import UsageError
    from services.view.labinfo import lab_info, run_lab_info
    from services.view.server import LiveView, ViewError

    info = None if args.config else run_lab_info(args.run, run_file.metadata())
    info = info or lab_info(lab)
    if info is None:
        raise UsageError(f"{args.run}: the recording does not say which region and robots it ran on (no "
                         "covfleet.lab metadata, no attached lab.toml); pass --config LAB.toml for the view")
    try:
        view = LiveView(info, host=args.view_host, port=args.view_port, name=f"covfleet replay {args.run}")
    except ViewError as exc:
        raise UsageError(str(exc)) from None
    replayer.on_publish = lambda item: view.feed(item.key, item.encoding, item.data)
    print(f"covfleet replay: Foxglove view at {view.url}", file=sys.stderr, flush=True)
    return view
