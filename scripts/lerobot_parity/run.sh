#!/usr/bin/env bash
# LeRobot's pi05 vs mosar.policy.pi05 on this CPU machine (Python 3.11, transformers 5.27), from
# LeRobot's source: `bash scripts/lerobot_parity/run.sh LEROBOT_CHECKOUT` (a git checkout of
# huggingface/lerobot). LeRobot >= 0.6 declares Python >= 3.12 and pins its own transformers, so a
# scratch copy of its src/ gets shims that change no model code: PEP 695 generics rewritten for 3.11,
# torchvision / cv2 stubbed (only its dataset and vision-policy modules use them), and one
# transformers-5.27 signature change in its Gemma wrapper (create_causal_mask). Its small pure-Python
# dependencies are installed into the scratch dir from the package index.
set -euo pipefail
SRC=${1:?usage: run.sh LEROBOT_CHECKOUT}
HERE=$(cd "$(dirname "$0")" && pwd)
PY=${PY:-$HERE/../../.venv/bin/python}
W=$(mktemp -d)
cp -r "$SRC/src/lerobot" "$W/lerobot"
files=$(grep -rlE "^\s*(def|class) \w+\[|^type \w+ =" "$W/lerobot" || true)
[ -n "$files" ] && sed -i -E 's/^(\s*(def|class) \w+)\[[^]]*\]/\1/; s/^type (\w+) =/\1 =/' $files
for f in utils/io_utils.py processor/pipeline.py datasets/streaming_dataset.py; do
  [ -f "$W/lerobot/$f" ] && sed -i '0,/^import /s//from typing import Generic, TypeVar\nT, TInput, TOutput = TypeVar("T"), TypeVar("TInput"), TypeVar("TOutput")\nimport /' "$W/lerobot/$f"
done
sed -i 's/^class DataProcessorPipeline(HubMixin):/class DataProcessorPipeline(HubMixin, Generic[TInput, TOutput]):/' "$W/lerobot/processor/pipeline.py"
sed -i 's/^class Backtrackable:/class Backtrackable(Generic[T]):/' "$W/lerobot/datasets/streaming_dataset.py"
"$PY" - "$W/lerobot/policies/pi_gemma.py" <<'PYEOF'
import sys
p = sys.argv[1]; s = open(p).read()
old = """        causal_mask = create_causal_mask(
            config=self.config,
            inputs_embeds=inputs_embeds,
            attention_mask=attention_mask,
            cache_position=cache_position,
            past_key_values=past_key_values,
            position_ids=position_ids,
        )"""
new = """        causal_mask = attention_mask if attention_mask is not None and attention_mask.dim() == 4 else create_causal_mask(
            config=self.config, inputs_embeds=inputs_embeds, attention_mask=attention_mask, cache=past_key_values,
            position_ids=position_ids)"""
if old in s:
    open(p, "w").write(s.replace(old, new))
PYEOF
stub() { local d="$W/stubs/$(echo "$1" | tr . /)"; mkdir -p "$(dirname "$d")"; [ -e "$d.py" ] || [ -d "$d" ] || printf 'def __getattr__(n):\n    return None\n' > "$d.py"; }
mkdir -p "$W/stubs/torchvision/transforms/v2"
printf 'def __getattr__(n):\n    return None\n' | tee "$W/stubs/torchvision/__init__.py" "$W/stubs/torchvision/transforms/__init__.py" >/dev/null
printf 'class Transform:\n    pass\nfrom . import functional\n' > "$W/stubs/torchvision/transforms/v2/__init__.py"
for m in torchvision.io torchvision.transforms.functional torchvision.transforms.v2.functional torchvision.models._utils torchvision.ops.misc cv2; do stub $m; done
"$PY" -m pip install -q --no-deps --target "$W/deps" draccus mergedeep typing_inspect mypy_extensions einops
export PYTHONPATH="$W:$W/deps:$W/stubs:$HERE/../../src" OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
for _ in $(seq 1 10); do  # stub any further module LeRobot's package imports pull in
  err=$("$PY" -c "import sys; sys.argv=['x']; exec(open('$HERE/parity.py').read().split('def main')[0])" 2>&1 | grep -o "No module named '[^']*'" | head -1 | cut -d"'" -f2 || true)
  [ -z "$err" ] && break
  case $err in torchvision.*) d="$W/stubs/$(echo "$err" | tr . /)"; [ -f "$d.py" ] && { mkdir -p "$d"; mv "$d.py" "$d/__init__.py"; }; stub "$err";; *) stub "$err";; esac
done
"$PY" "$HERE/parity.py"
