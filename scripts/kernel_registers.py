"""Registers and stack frame (bytes of local memory) per kernel of rockrl's Warp modules, compiled for sm_90 here
(cubin through Warp's NVRTC, no GPU needed): the occupancy a kernel can reach on an H100 follows from its registers.

    pip install pyelftools
    PYTHONPATH=. python scripts/kernel_registers.py [rockrl.sim.dem rockrl.sim.world ...]
"""
import warp as wp, importlib, tempfile, sys, struct, pathlib
from elftools.elf.elffile import ELFFile
wp.init()
for name in sys.argv[1:] or ["rockrl.sim.dem", "rockrl.sim.world"]:
    d = tempfile.mkdtemp()
    wp.compile_aot_module(importlib.import_module(name), arch=90, module_dir=d, use_ptx=False)
    for p in pathlib.Path(d).rglob("*.cubin"):
        f = ELFFile(open(p, "rb"))
        syms = {i: s.name for i, s in enumerate(f.get_section_by_name(".symtab").iter_symbols())}
        b = f.get_section_by_name(".nv.info").data(); i = 0; rows = {}
        while i + 4 <= len(b):
            fmt, attr = b[i], b[i + 1]
            if fmt == 4:
                size = struct.unpack_from("<H", b, i + 2)[0]
                if attr in (0x2f, 0x12):
                    sym, v = struct.unpack_from("<II", b, i + 4)
                    rows.setdefault(syms.get(sym, sym), {})["regs" if attr == 0x2f else "frame"] = v
                i += 4 + size
            else:
                i += 4
        for k, v in sorted(rows.items()):
            if "forward" in str(k):
                print(f"{name:18s} {str(k).split('_cuda')[0][-70:]:70s} {v}")
