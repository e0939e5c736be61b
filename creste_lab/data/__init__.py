"""Datasets on disk: the CODa layout (reader and writer), atomic writes, npz files, a sequence's optional ground truth
and the class vocabulary it uses, and the bundled sample."""
