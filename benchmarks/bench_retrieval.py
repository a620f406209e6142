"""Time chunked top-100 search against a dense matrix product of the same problem.

Default: 10,000 queries against 1,000,000 random 512-d float32 features (a 2 GB gallery). The
dense Q x G score matrix of that size is 40 GB, so the dense baseline multiplies the queries with
the first ``--dense-gallery`` items only (default 100,000: a 4 GB matrix), takes its top-100,
and scales that time linearly to the full gallery: what a dense approach would cost if memory
allowed, without its 40 GB. Both use the same threads, in the same run.

    .venv/bin/python -m benchmarks.bench_retrieval [--queries N] [--gallery N] [--threads N]

Peak RSS is read after the search and again after the dense baseline, so the first figure is
the search's own peak (gallery included).
"""

from __future__ import annotations

import argparse

import torch

from g2cl.search.retrieval import search

from .measure import machine, peak_rss_mb, ratio, stopwatch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=10_000)
    parser.add_argument("--gallery", type=int, default=1_000_000, help="gallery items")
    parser.add_argument("--dim", type=int, default=512, help="feature dimension")
    parser.add_argument("--k", type=int, default=100, help="top-k kept per query")
    parser.add_argument("--dense-gallery", type=int, default=100_000,
                        help="gallery items in the dense baseline's one matrix product")
    parser.add_argument("--query-chunk", type=int, default=2048)
    parser.add_argument("--gallery-chunk", type=int, default=32768)
    parser.add_argument("--positives", type=int, default=0,
                        help="also count the positions of this many positives per query")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    print(machine().header())
    generator = torch.Generator().manual_seed(0)
    with stopwatch() as making:
        gallery = torch.randn(args.gallery, args.dim, generator=generator)
        queries = torch.randn(args.queries, args.dim, generator=generator)
        positives = None
        if args.positives:
            positives = torch.randint(0, args.gallery, (args.queries, args.positives),
                                      generator=generator).numpy()
    print(f"features: {args.queries:,} queries, {args.gallery:,} gallery, d={args.dim}, "
          f"{args.threads} threads, device {args.device} "
          f"(made in {making.wall_s:.1f} s)")
    print(f"memory before search: peak RSS {peak_rss_mb():,.0f} MB")

    with stopwatch() as searching:
        result = search(queries, gallery, args.k, positives=positives, device=args.device,
                        query_chunk=args.query_chunk, gallery_chunk=args.gallery_chunk)
        if args.device != "cpu":
            torch.cuda.synchronize()
    search_s = searching.wall_s
    flops = 2.0 * args.queries * args.gallery * args.dim
    print(f"chunked search top-{args.k}: {search_s:.1f} s ({args.queries / search_s:,.0f} "
          f"queries/s, {flops / search_s / 1e9:.0f} GFLOP/s of product), "
          f"chunks {args.query_chunk} x {args.gallery_chunk}, peak RSS {peak_rss_mb():,.0f} MB")

    # Check a few queries against their full brute-force rows (one 1 x G product each).
    normalised = gallery / gallery.norm(dim=1, keepdim=True)
    for row in torch.randint(0, args.queries, (3,), generator=generator).tolist():
        query = queries[row] / queries[row].norm()
        expected = (normalised @ query).topk(args.k).indices.numpy()
        if set(expected) != set(result.indices[row]):
            raise SystemExit(f"query {row}: chunked top-{args.k} differs from brute force")
    del normalised

    dense_items = min(args.dense_gallery, args.gallery)
    dense_gallery = gallery[:dense_items]
    with stopwatch() as dense:
        scores = (queries / queries.norm(dim=1, keepdim=True)) @ (
            dense_gallery / dense_gallery.norm(dim=1, keepdim=True)).T
        scores.topk(args.k, dim=1)
        if args.device != "cpu":
            torch.cuda.synchronize()
    dense_s = dense.wall_s
    scale = args.gallery / dense_items
    print(f"dense baseline: normalise + one {args.queries:,} x {dense_items:,} product "
          f"+ top-{args.k} in {dense_s:.1f} s; x{scale:g} to {args.gallery:,} items = {dense_s * scale:.1f} s "
          f"(its full matrix would be {args.queries * args.gallery * 4 / 1e9:,.0f} GB); "
          f"peak RSS now {peak_rss_mb():,.0f} MB")
    print(f"chunked / dense-extrapolated time: {ratio(search_s, dense_s * scale):.2f}")


if __name__ == "__main__":
    main()
