"""Check the relative links (files and #anchors) of README.md, docs/*.md and benchmarks/results/README.md.

    python docs/check_links.py    # exit status 1 when a link is broken
"""
import re, sys
from pathlib import Path
ROOT = Path(__file__).resolve().parents[1]
files = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "benchmarks/results/README.md"]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")

def slug(h):
    h = h.strip().lower()
    h = re.sub(r"[^\w\- ]", "", h)      # GitHub: drop punctuation (keeps letters, digits, _, -, space)
    return h.replace(" ", "-")

def anchors(path):
    out, seen, fence = set(), {}, False
    for line in path.read_text().split("\n"):
        if line.startswith("```"):
            fence = not fence
        if fence: continue
        m = re.match(r"^(#{1,6})\s+(.*)$", line)
        if m:
            s = slug(m.group(2))
            n = seen.get(s, 0); seen[s] = n + 1
            out.add(s if n == 0 else f"{s}-{n}")
    return out

bad = n = 0
for f in files:
    text = f.read_text()
    text_nocode = re.sub(r"```.*?```", "", text, flags=re.S)
    for target in LINK.findall(text_nocode):
        if re.match(r"^[a-z]+://", target) or target.startswith("mailto:"): continue
        n += 1
        path, _, frag = target.partition("#")
        dest = (f.parent / path).resolve() if path else f
        ok = dest.exists()
        if ok and frag:
            ok = dest.suffix == ".md" and frag in anchors(dest)
        if not ok:
            bad += 1
            print(f"BROKEN {f.relative_to(ROOT)}: {target}")
print(f"{n} relative links checked in {len(files)} files, {bad} broken")
sys.exit(bool(bad))
