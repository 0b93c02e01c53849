"""The networks and their weights: group sampling and windows, gift's CNNs and XFeat's,
precision, the fused norm kernel, the weights manifest."""
