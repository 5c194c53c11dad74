"""What every package of the project shares and nothing else owns: units and their conversions
(:mod:`common.units`: the one helper between Hz and rad/s) and the commands' progress bar
(:mod:`common.progress`). numpy and tqdm only; imports nothing of the project."""
