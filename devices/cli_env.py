"""``geosem env``: print the versions, devices and settings a bug report needs."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

HELP = "print python/torch/torch-npu/CANN versions, visible devices and the resolved device"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default="auto",
                        help="device to resolve: auto | npu | cuda | cpu, optionally npu:3 (default auto)")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument("--deterministic", action="store_true",
                        help="apply the deterministic mode of run.deterministic=true first and report it")


def _or(value: Any, missing: str = "not installed") -> str:
    return missing if value is None else str(value)


def _torch_npu_line(npu: dict[str, Any]) -> str:
    if not npu["installed"]:
        return npu["reason"]
    if npu["reason"] is None:
        return f"{_or(npu['version'], '?')}, {npu['count']} NPU(s)"
    return f"{_or(npu['version'], '?')}, unavailable: {npu['reason']}"


def _cann_line(cann: dict[str, Any]) -> str:
    if cann["home"] is None:
        return "not found (searched " + ", ".join(cann["searched"]) + ")"
    return f"{cann['version'] or 'unknown version'} at {cann['home']} (from {cann['source']})"


def _device_lines(report: dict[str, Any]) -> list[str]:
    cuda, npu, res = report["cuda"], report["npu"], report["resolved"]
    names = ", ".join(cuda["names"]) or "-"
    built = _or(cuda["torch_cuda"], "none")
    lines = [f"cuda devices: {cuda['count']} ({names}); torch built with CUDA {built}",
             f"npu devices: {npu['count']}"]
    if res.get("error"):
        return lines + [f"resolved device ({res['requested']}): UNAVAILABLE: {res['error']}"]
    lines += [f"resolved device ({res['requested']}): {res['device']}",
              f"bf16 supported: {res['bf16_supported']}",
              f"distributed backend: {res['backend']} (rank {res['rank']}, local rank {res['local_rank']}, "
              f"world size {res['world_size']})"]
    lines += [f"  skipped {reason}" for reason in res["skipped"]]
    return lines


def _deterministic_line(d: dict[str, Any]) -> str:
    head = "deterministic mode (run.deterministic=true, applied)" if d["applied"] else \
        "deterministic mode (this process; --deterministic applies run.deterministic=true)"
    return (f"{head}: torch.use_deterministic_algorithms {d['deterministic_algorithms']} "
            f"(warn_only {d['warn_only']}), cudnn.deterministic {d['cudnn_deterministic']}, "
            f"cudnn.benchmark {d['cudnn_benchmark']}, CUBLAS_WORKSPACE_CONFIG "
            f"{_or(d['CUBLAS_WORKSPACE_CONFIG'], '<unset>')}, HCCL_DETERMINISTIC "
            f"{_or(d['HCCL_DETERMINISTIC'], '<unset>')}")


def format_report(report: dict[str, Any]) -> str:
    pk = report["packages"]
    lines = [f"python: {report['python']} ({report['executable']})", f"platform: {report['platform']}"]
    if "torch_import_error" in report:
        lines.append(f"torch: {_or(pk['torch'])}, FAILED TO IMPORT: {report['torch_import_error']} "
                     f"(set TORCH_DEVICE_BACKEND_AUTOLOAD=0 if a torch backend extension is broken)")
    else:
        lines += [f"torch: {report['torch']}", f"torch-npu: {_torch_npu_line(report['npu'])}"]
        lines += [f"  note: {n}" for n in report["npu"]["notes"]]
    lines.append(f"CANN: {_cann_line(report['cann'])}")
    lines += [f"{name}: {_or(pk[name])}" for name in ("accelerate", "deepspeed", "transformers")]
    if "resolved" in report:
        lines += _device_lines(report)
    if "deterministic" in report:
        lines.append(_deterministic_line(report["deterministic"]))
    if "fingerprint" in report:
        from devices.fingerprint import summary

        fp = report["fingerprint"]
        lines.append(f"machine fingerprint {summary(fp)}")
        isa = " ".join(fp["cpu"]["isa_flags"]) or "-"
        lines.append(f"  CPU ISA flags: {isa}; MKL: {fp['torch'].get('mkl', 'no')}; "
                     f"LAPACK: {fp['torch'].get('lapack', '?')}")
    env = report["env"]
    lines.append(f"TORCH_DEVICE_BACKEND_AUTOLOAD: {_or(env['TORCH_DEVICE_BACKEND_AUTOLOAD'], '<unset>')}")
    eps = report["torch_backend_entry_points"]
    lines.append("torch backend entry points: " + (", ".join(eps) if eps else "none"))
    lines += [f"{k}={v}" for k, v in env.items() if v is not None and k != "TORCH_DEVICE_BACKEND_AUTOLOAD"]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from devices.report import collect_report

    report = collect_report(args.device, deterministic=args.deterministic)
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    if "torch_import_error" in report or report["resolved"].get("error"):
        print("geosem env: the requested device cannot be used (see above)", file=sys.stderr)
        return 1
    return 0
