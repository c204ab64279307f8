"""How predictable is the first action of a non-CoT sample from its current views?

A development tool: it asks whether the signal the policy must learn is there at all, with
classifiers far cheaper than the transformer. Input is `fantasyvln prepare export --format swift`
output. Features are the three current views shrunk to SIDE x SIDE pixels, optionally with the
current subtask's target category (one-hot, read off the mission and the stop count: an oracle
the policy does not get). The split keeps the first 80% of the records for training and the last
20% for testing; records come in trajectory order, so the test houses are unseen (a random split
would leak, since augmented copies share their current views).

    python probe.py samples.jsonl [--side 16]
"""

import argparse
import json
import re

import numpy as np
from PIL import Image
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import roc_auc_score

ACTIONS = ["stop", "left", "forward", "right"]
NON_COT = "<no_textual_think><no_visual_think>"


def load(path, side):
    feats, first, target = [], [], []
    for line in open(path):
        rec = json.loads(line)
        user, answer = rec["messages"][0]["content"], rec["messages"][-1]["content"]
        if not user.startswith(NON_COT):
            continue
        acts = re.findall(r"<\|(stop|left|forward|right)\|>", answer.split("<answer>")[-1])
        mission = re.search(r"mission is: (.*)\n", user).group(1)
        stops = int(re.search(r"output <\|stop\|> (\d+) times", user).group(1))
        targets = re.findall(r"the ([a-z ]+?) in the", mission)
        views = [
            np.asarray(Image.open(p).convert("RGB").resize((side, side), Image.BILINEAR), np.float32)
            for p in rec["images"][-3:]
        ]
        feats.append(np.concatenate([v.ravel() / 255.0 for v in views]))
        first.append(ACTIONS.index(acts[0]))
        target.append(targets[min(stops, len(targets) - 1)] if targets else "")
    cats = sorted(set(target))
    onehot = np.eye(len(cats))[[cats.index(t) for t in target]]
    return np.array(feats), np.array(first), onehot


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("samples")
    ap.add_argument("--side", type=int, default=16)
    a = ap.parse_args()
    x, y, onehot = load(a.samples, a.side)
    n = len(y)
    tr, te = np.arange(int(0.8 * n)), np.arange(int(0.8 * n), n)
    prior = np.bincount(y[te], minlength=4) / len(te)
    print(f"{n} samples; test first-action prior (stop left forward right): {np.round(prior, 3)}")
    lin = LogisticRegression(C=0.1, max_iter=3000).fit(x[tr], y[tr])
    print(f"logistic, 4 actions: test accuracy {(lin.predict(x[te]) == y[te]).mean():.3f} "
          f"(majority {prior.max():.3f})")
    stop = (y == 0).astype(int)
    for name, f in [("views", x), ("views + oracle target", np.hstack([x, onehot]))]:
        gb = HistGradientBoostingClassifier(max_iter=300, learning_rate=0.05).fit(f[tr], stop[tr])
        p = gb.predict_proba(f[te])[:, 1]
        recall = ((p > 0.5) & (stop[te] == 1)).sum() / max(1, stop[te].sum())
        print(f"boosted trees, stop vs not, {name}: AUC {roc_auc_score(stop[te], p):.3f}, "
              f"recall at 0.5 {recall:.3f}")


if __name__ == "__main__":
    main()
