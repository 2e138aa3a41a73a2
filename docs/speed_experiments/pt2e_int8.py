"""PT2E static int8 (torchao's X86InductorQuantizer) against eager and compiled fp32: an experiment, not a backend.

Run by hand in the project's venv after `pip install torchao==0.18.0` (not a dependency):
    python docs/speed_experiments/pt2e_int8.py [INPUT_SIZE]
It quantizes every 2-D convolution of the shipped weights (per-channel int8 weights, uint8 activations,
calibrated on 32 synthetic frames), compiles with Inductor and frozen weights, and prints the top-1 agreement
with eager fp32 on 100 other frames (the benchmark's rule) and the forward time of each path, interleaved.
"""

import dataclasses
import statistics
import sys
import time

import numpy as np
import torch
import torchao.quantization.pt2e.quantizer.x86_inductor_quantizer as x86
from torchao.quantization.pt2e.quantize_pt2e import convert_pt2e, prepare_pt2e

from aegdn_core.agreement import scene_crop, scene_inputs, synthetic_scene, top1_agreement
from aegdn_core.backends import make_backend
from aegdn_core.checkpoint import load_checkpoint
from aegdn_core.fusion import fold_batchnorm
from aegdn_core.model import build_model
from aegdn_core.pipeline import default_weights_path
from aegdn_core.postprocess import PostprocessConfig


def _every_convolution(quantizer, graph_module, config, filter_fn=None):
    # The quantizer's conv+add / conv+relu pattern matchers refuse the dense blocks (one convolution's output
    # feeds several consumers: "Input partition has more than one output node"), so each convolution is
    # annotated on its own and its neighbours stay fp32.
    for node in graph_module.graph.nodes:
        if node.op == "call_function" and node.target == torch.ops.aten.conv2d.default:
            if not x86._skip_annotate([node], filter_fn):
                quantizer._annotate_conv_node_helper(node, True, config)


x86.X86InductorQuantizer._annotate_conv2d_fusion_pattern = _every_convolution


def main() -> None:
    torch.set_num_threads(2)
    loaded = load_checkpoint(default_weights_path())
    size = int(sys.argv[1]) if len(sys.argv) > 1 else 300
    config = dataclasses.replace(loaded.config, input_size=size)
    model = build_model(config)
    model.load_state_dict(loaded.model.state_dict())
    model.eval()
    rng = np.random.default_rng(0)
    inputs = scene_inputs([synthetic_scene(rng) for _ in range(132)], scene_crop(size), config.modality)
    calibration, frames = inputs[100:], inputs[:100]
    with torch.inference_mode():
        reference = [model(x) for x in frames]

    quantizer = x86.X86InductorQuantizer()
    quantizer.set_global(x86.get_default_x86_inductor_quantization_config())
    with torch.no_grad():
        exported = torch.export.export(fold_batchnorm(model).eval(), (calibration[0],)).module()
        prepared = prepare_pt2e(exported, quantizer)
        for batch in calibration:
            prepared(batch)
        quantized = torch.compile(convert_pt2e(prepared))

    def int8(batch):
        with torch._inductor.config.patch(freezing=True), torch.no_grad():
            return quantized(batch)

    int8(frames[0])
    agreement = top1_agreement(reference, int8, frames, PostprocessConfig())
    print(f"int8 top-1 agreement {agreement.top1_matches} of {agreement.scenes}, mean |error| {agreement.mean_abs_error}")
    eager = make_backend(model, "eager", "fp32")
    compiled = make_backend(model, "compiled", "fp32")
    calls = {"eager fp32": eager, "compiled fp32": compiled, "PT2E int8": int8}
    times = {name: [] for name in calls}
    for round_index in range(40):
        for name, call in calls.items():
            started = time.perf_counter()
            call(frames[0])
            if round_index >= 5:
                times[name].append((time.perf_counter() - started) * 1e3)
    base = statistics.median(times["eager fp32"])
    for name, values in times.items():
        print(f"{name:14s} {statistics.median(values):6.1f} ms  {statistics.median(values) / base:.3f}x eager fp32")


if __name__ == "__main__":
    main()
