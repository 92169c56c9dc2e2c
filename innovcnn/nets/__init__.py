"""Networks: ResNet-18 backbone, PVNet, Innovation CNN."""
