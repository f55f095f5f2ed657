"""Writes notebooks/02_budgets.ipynb (run: python notebooks/make_02.py)."""

from pathlib import Path

import nbformat as nbf

cells = [
    nbf.v4.new_markdown_cell(
        "# 02 - FLOPs budgets over the whole space\n\n"
        "How many of the 1.3e92 architectures fit under the paper's 5 and 10 GFLOPs budgets at "
        "the `linemod` preset (512x512), the FLOPs distribution of a uniformly random "
        "architecture, and uniform samples under a budget. The counts are guaranteed brackets "
        "(`count_lower <= N <= count_upper`); the samples are exactly uniform among the "
        "architectures that fit (`archtools.budget`)."
    ),
    nbf.v4.new_code_cell(
        "from archtools.space import Arch, SearchSpace\n"
        "from archtools.budget import (\n"
        "    BudgetSampler, count_under_budget, flops_distribution, sample_under_budget)\n"
        "from archtools.flops import arch_cost\n"
        "H, W = 512, 512\n"
        "sp = SearchSpace.full()\n"
        "counts = {g: count_under_budget(sp, g * 10**9, H, W) for g in (5, 10)}\n"
        "for g, c in counts.items():\n"
        "    print(f'{g:>2} GFLOPs: {c.count_lower:.6e} .. {c.count_upper:.6e} architectures, '\n"
        "          f'{c.fraction:.3e} of the space (relative width {c.relative_width:.1e})')\n"
        "    assert c.count_lower <= c.count_upper and c.relative_width <= 1e-3"
    ),
    nbf.v4.new_markdown_cell(
        "The exact count is a Python integer between the two bounds; the bracket width comes from "
        "binning the subset sums (refined until it is below 1e-3) and from a proven bound on the "
        "floating-point error of the convolution."
    ),
    nbf.v4.new_code_cell(
        "d = flops_distribution(sp, H, W, bins=4096)\n"
        "print(f'mean {float(d.mean_flops) / 1e9:.3f} GFLOPs (exact), std {d.std_flops / 1e9:.3f}')\n"
        "for q in (0.001, 0.5, 0.999):\n"
        "    lo, hi = d.quantiles[q]\n"
        "    print(f'quantile {q}: {lo / 1e9:.3f} .. {hi / 1e9:.3f} GFLOPs')"
    ),
    nbf.v4.new_code_cell(
        "import matplotlib.pyplot as plt\n"
        "fig, ax = plt.subplots(figsize=(7, 3.5))\n"
        "ax.plot(d.starts / 1e9, d.log10_counts())\n"
        "for g in counts:\n"
        "    ax.axvline(g, color='C3', ls='--')\n"
        "ax.set_xlabel('GFLOPs (fvcore)')\n"
        "ax.set_ylabel(f'log10 architectures per {d.bin_flops / 1e6:.2f} MFLOPs')\n"
        "fig.tight_layout()"
    ),
    nbf.v4.new_markdown_cell(
        "Uniform samples under 5 GFLOPs, without rejecting from the whole space (where one "
        "architecture in 1e12 would fit): every one is checked exactly against the budget."
    ),
    nbf.v4.new_code_cell(
        "sampler = BudgetSampler(sp, 5 * 10**9, H, W)\n"
        "out = sampler.sample(2000, rng=0)\n"
        "print(f'{sampler.stats.acceptance:.0%} of proposals kept')\n"
        "masks, fusions = sample_under_budget(sp, 5 * 10**9, 3, H, W, rng=1)\n"
        "for m, f in zip(masks, fusions):\n"
        "    a = Arch(tuple(int(x) for x in m), int(f))\n"
        "    g = arch_cost(a, H, W).total_flops / 1e9\n"
        "    print(a.compact_id()[:40] + '...', f'{g:.3f} GFLOPs')\n"
        "    assert g <= 5"
    ),
    nbf.v4.new_markdown_cell(
        "A check of the count that uses no convolution at all: the sampler's acceptance rate "
        "gives an unbiased estimate of the number of architectures under the budget."
    ),
    nbf.v4.new_code_cell(
        "est, se = sampler.count_estimate()\n"
        "c = counts[5]\n"
        "print(f'Monte Carlo {est:.4e} +- {se:.1e}; bracket {c.count_lower:.4e} .. {c.count_upper:.4e}')\n"
        "assert c.count_lower - 5 * se <= est <= c.count_upper + 5 * se"
    ),
]
nb = nbf.v4.new_notebook(
    cells=cells,
    metadata={"kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"}},
)
nbf.write(nb, Path(__file__).with_name("02_budgets.ipynb"))
