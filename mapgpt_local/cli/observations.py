"""Commands that make observations: import-observations (published captions),
views (rendered from skyboxes), caption (a captioner over rendered views)."""

from __future__ import annotations

from pathlib import Path

from .options import POSITIVE, bounded, scan_list


def add_commands(sub) -> dict:
    imp = sub.add_parser("import-observations",
                         help="write captions.json from NavGPT's or LangNav's published observations of every viewpoint")
    release = imp.add_mutually_exclusive_group(required=True)
    release.add_argument("--navgpt", type=Path, metavar="DIR",
                         help="NavGPT's release: a folder holding observations_list/, objects_list/ "
                              "(and observations_list_summarized/)")
    release.add_argument("--langnav", type=Path, metavar="DIR",
                         help="LangNav's release: a folder holding r2r_blip_DETR_vis2text/")
    imp.add_argument("--output", type=Path, required=True, help="the captions.json to write")
    imp.add_argument("--data-dir", type=Path, default=None,
                     help="data directory whose connectivity lists the viewpoints (default: $MAPGPT_DATA)")
    imp.add_argument("--scans", default=None, help="comma-separated scans (default: every scan of the data)")
    imp.add_argument("--text", default="elevation", choices=["elevation", "direction", "summary"],
                     help="NavGPT: each view's own BLIP-2 line (its elevation's), the direction's three lines, "
                          "or NavGPT's one-sentence summary of the direction")
    imp.add_argument("--no-objects", action="store_true",
                     help="leave out the release's object lists (NavGPT's objects per direction, LangNav's DETR "
                          "detections); runs then name BBoxes.json objects")
    imp.add_argument("--max-distance", type=bounded(float, 0.0), default=None, metavar="M",
                     help="NavGPT: only objects within M metres")
    imp.add_argument("--min-confidence", type=bounded(float, 0.0, 1.0), default=0.0,
                     help="LangNav: only detections at least this confident")
    imp.add_argument("--quiet", action="store_true", help="no progress bar")

    views = sub.add_parser("views", help="render the 36 views of every viewpoint from Matterport3D skyboxes (one-stage images)")
    views.add_argument("--data-dir", type=Path, default=None,
                       help="data directory whose connectivity lists the viewpoints and their poses (default: $MAPGPT_DATA)")
    views.add_argument("--matterport", type=Path, required=True,
                       help="the Matterport3D release: <scan>/matterport_skybox_images/<viewpoint>_skybox_small.jpg")
    views.add_argument("--output", type=Path, required=True, help="images folder: <scan>/<viewpoint>/<view>.jpg")
    views.add_argument("--scans", default=None, help="comma-separated scans (default: every scan with skyboxes)")
    views.add_argument("--workers", type=POSITIVE, default=None, help="processes (default: this process's cores)")
    views.add_argument("--quiet", action="store_true", help="no progress bar")

    caption = sub.add_parser("caption", help="caption the rendered views with a transformers model (two-stage captions.json)")
    caption.add_argument("--data-dir", type=Path, default=None, help="data directory whose connectivity lists the viewpoints")
    caption.add_argument("--images", type=Path, required=True, help="the views: <scan>/<viewpoint>/<view>.jpg")
    caption.add_argument("--model", type=Path, required=True, help="a transformers image-to-text model folder (BLIP, BLIP-2, ...)")
    caption.add_argument("--output", type=Path, required=True, help="captions.json to write (resumed when it exists)")
    caption.add_argument("--scans", default=None, help="comma-separated scans (default: every scan with images)")
    caption.add_argument("--all-views", action="store_true", help="all 36 views (default: the views a run shows)")
    caption.add_argument("--prompt", default=None, help="a text prompt for models that take one (Florence-2, VLMs)")
    caption.add_argument("--batch-size", type=POSITIVE, default=8)
    caption.add_argument("--max-new-tokens", type=POSITIVE, default=30)
    caption.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    caption.add_argument("--quiet", action="store_true", help="no progress bar")
    return {"import-observations": cmd_import_observations, "views": cmd_views, "caption": cmd_caption}


def cmd_import_observations(args) -> int:
    from ..data import DataDir, default_data_dir
    from ..observe.releases import ImportSettings, import_observations

    release = "navgpt" if args.navgpt else "langnav"
    settings = ImportSettings(release, text=args.text, objects=not args.no_objects,
                              max_distance=args.max_distance, min_confidence=args.min_confidence)
    data = DataDir(args.data_dir or default_data_dir())
    done = import_observations(settings, args.navgpt or args.langnav, data, args.output,
                               scans=scan_list(args.scans), progress=not args.quiet)
    print(f"{done['viewpoints']} viewpoints ({done['views']} views) of {done['scans']} scans from {release} "
          f"into {args.output}")
    return 0


def cmd_views(args) -> int:
    from ..data import DataDir, default_data_dir
    from ..observe.render_views import render_views

    data = DataDir(args.data_dir or default_data_dir())
    scans = scan_list(args.scans)
    summary = render_views(data, args.matterport, args.output, scans=scans, workers=args.workers,
                           progress=not args.quiet)
    print(f"{summary['rendered']} viewpoints rendered ({summary['views']} views), {summary['skipped']} already "
          f"there, {summary['scans']} scans, into {args.output}")
    return 0


def cmd_caption(args) -> int:
    from ..data import DataDir, default_data_dir
    from ..observe.captioning import Captioner, caption_views

    data = DataDir(args.data_dir or default_data_dir())
    scans = scan_list(args.scans)
    captioner = Captioner(args.model, device=args.device, prompt=args.prompt, max_new_tokens=args.max_new_tokens)
    summary = caption_views(data, args.images, captioner, args.output, scans=scans, all_views=args.all_views,
                            batch_size=args.batch_size, progress=not args.quiet)
    print(f"{summary['captioned']} views captioned, {summary['kept']} already in {args.output} "
          f"({summary['views']} in all)")
    return 0
