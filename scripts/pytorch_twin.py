#!/usr/bin/env python3
"""PyTorch twin of `icod bench step`: the same agent, walk and training iteration, timed.

icod's agent (`icod_distill::model`) and the bench's training iteration
(`icod_distill::train::bench_step`) written independently in PyTorch over icod's variable
names, so the two frameworks can be timed on the same work on the same CPU (issue 15):
text encoding once per episode (the cross-attention keys and values of the instruction
projected once, as icod does), then per decision the panorama encoder, the node gather, the
local and global cross-modal encoders and the fused decision, the cross-entropy against the
first candidate; one backward pass, global gradient clipping, AdamW (decay on matrices only).

Before timing it proves it computes what icod computes: `icod bench step --preset P --batch B
--decisions D --write-twin DIR` writes icod's initial weights, the fixed walk and, with dropout
off, icod's loss, every gradient, the gradient norm and the loss after one AdamW step; this
script loads them, repeats the iteration and reports the largest differences. Then it times
iterations with dropout on, as the bench does.

    python3 scripts/pytorch_twin.py DIR [--threads N] [--seconds S] [--json]

Needs torch and safetensors (pip install torch safetensors); icod's tests do not.
"""
import argparse
import json
import math
import os
import sys
import time

import torch
import torch.nn.functional as F
from safetensors.torch import load_file

MASKED_LOGIT = -1e9
MASK_BIAS = 1e9
TYPE_STOP, TYPE_MEM = 2, 3


class Twin:
    """icod's `Agent` as a function of a dict of tensors named as icod names its variables."""

    def __init__(self, cfg, params):
        self.cfg = cfg
        self.p = params
        self.h = cfg["hidden"]
        self.heads = cfg["heads"]
        self.d = self.h // self.heads
        self.eps = cfg["layer_norm_eps"]
        self.train = False

    # --- building blocks -------------------------------------------------------------------
    def drop(self, x, p):
        return F.dropout(x, p, True) if self.train and p > 0 else x

    def lin(self, x, name):
        return F.linear(x, self.p[name + ".weight"], self.p.get(name + ".bias"))

    def ln(self, x, name):
        return F.layer_norm(x, (x.shape[-1],), self.p[name + ".weight"], self.p[name + ".bias"],
                            self.eps)

    def split(self, x):
        b, t, _ = x.shape
        return x.view(b, t, self.heads, self.d).transpose(1, 2)

    def keys_values(self, kv, name):
        return self.split(self.lin(kv, name + ".self.key")), self.split(self.lin(kv, name + ".self.value"))

    def attend(self, x, kv, bias, name):
        """BERT attention with residual and LayerNorm; `kv` = (keys, values) in heads."""
        k, v = kv
        q = self.split(self.lin(x, name + ".self.query"))
        probs = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(self.d) + bias, -1)
        b, t, _ = x.shape
        ctx = (self.drop(probs, self.cfg["attn_dropout"]) @ v).transpose(1, 2).reshape(b, t, self.h)
        out = self.drop(self.lin(ctx, name + ".output.dense"), self.cfg["dropout"])
        return self.ln(out + x, name + ".output.LayerNorm")

    def ffn(self, x, name):
        u = self.lin(x, name + ".intermediate.dense")
        u = F.gelu(u) if self.cfg["activation"] == "gelu" else torch.relu(u)
        out = self.drop(self.lin(u, name + ".output.dense"), self.cfg["dropout"])
        return self.ln(out + x, name + ".output.LayerNorm")

    def self_layers(self, x, bias, prefix, count):
        for l in range(count):
            name = f"{prefix}.encoder.layer.{l}"
            x = self.attend(x, self.keys_values(x, name + ".attention"), bias, name + ".attention")
            x = self.ffn(x, name)
        return x

    def head(self, x, name):
        y = self.ln(torch.relu(self.lin(x, name + ".dense")), name + ".LayerNorm")
        return self.lin(y, name + ".out").squeeze(-1)

    @staticmethod
    def key_bias(mask):  # [B, T] → [B, 1, 1, T]
        return ((mask.float() - 1) * MASK_BIAS)[:, None, None, :]

    # --- the agent -------------------------------------------------------------------------
    def encode_text(self, tokens, mask):
        p = self.p
        x = p["text.embeddings.word_embeddings.weight"][tokens]
        x = x + p["text.embeddings.position_embeddings.weight"][: tokens.shape[1]][None]
        x = self.drop(self.ln(x, "text.embeddings.LayerNorm"), self.cfg["dropout"])
        bias = self.key_bias(mask)
        x = self.self_layers(x, bias, "text", self.cfg["text_layers"])
        # The cross-attention keys/values of every cross layer, once per episode.
        kv = {
            enc: [self.keys_values(x, f"{enc}.encoder.layer.{l}.cross_attention")
                  for l in range(self.cfg["cross_layers"])]
            for enc in ("local", "global")
        }
        return dict(kv=kv, bias=bias)

    def encode_panorama(self, feats, angles, mask):
        feats = self.drop(feats, self.cfg["feat_dropout"])
        e = "visual.embeddings"
        x = self.ln(self.lin(feats, e + ".img_linear"), e + ".img_LayerNorm")
        x = x + self.ln(self.lin(angles, e + ".ang_linear"), e + ".ang_LayerNorm")
        x = self.drop(self.ln(x, e + ".LayerNorm"), self.cfg["dropout"])
        bias = self.key_bias(mask)
        x = self.self_layers(x, bias, "visual", self.cfg["pano_layers"])
        scores = self.lin(x, "visual.gaa").squeeze(-1) + bias[:, 0, 0]
        pooled = (torch.softmax(scores, -1)[:, None] @ x)[:, 0]
        return x, pooled

    def cross(self, x, text, self_bias, enc):
        for l in range(self.cfg["cross_layers"]):
            name = f"{enc}.encoder.layer.{l}"
            x = self.attend(x, text["kv"][enc][l], text["bias"], name + ".cross_attention")
            x = self.attend(x, self.keys_values(x, name + ".attention"), self_bias, name + ".attention")
            x = self.ffn(x, name)
        return x

    def step(self, text, pano, angles, view_mask, view_to_node, node_embeds, node_mask,
             node_visited, node_steps, node_dist, mem):
        p, h = self.p, self.h
        b, v, _ = pano.shape
        n = node_mask.shape[1]
        nav = ((view_to_node >= 0) & (view_mask > 0)).long()
        ones2 = torch.ones(b, 2, dtype=torch.uint8)

        # Local: [STOP], [MEM], the views.
        types = p["local.embeddings.token_type_embeddings.weight"]
        views = self.lin(pano, "local.embeddings.view_linear") + self.lin(angles, "local.embeddings.ang_linear")
        views = views + types[nav]
        x = torch.cat([types[TYPE_STOP].expand(b, 1, h), (mem + types[TYPE_MEM])[:, None], views], 1)
        x = self.drop(self.ln(x, "local.embeddings.LayerNorm"), self.cfg["dropout"])
        local = self.cross(x, text, self.key_bias(torch.cat([ones2, view_mask], 1)), "local")
        ls = self.head(local, "local.head")
        local_logits = torch.cat([ls[:, :1], ls[:, 2:]], 1)

        # Global: [STOP], [MEM], the map's nodes, a per-head distance slope on the keys.
        visited = ((node_visited > 0) & (node_mask > 0)).long()
        types = p["global.embeddings.token_type_embeddings.weight"]
        steps = node_steps.clamp(max=self.cfg["max_steps"] - 1)
        nodes = self.lin(node_embeds, "global.embeddings.node_linear")
        nodes = nodes + p["global.embeddings.step_embeddings.weight"][steps] + types[visited]
        x = torch.cat([types[TYPE_STOP].expand(b, 1, h), (mem + types[TYPE_MEM])[:, None], nodes], 1)
        x = self.drop(self.ln(x, "global.embeddings.LayerNorm"), self.cfg["dropout"])
        dist = torch.cat([torch.zeros(b, 2), node_dist], 1)
        dist_bias = F.linear(dist[..., None], p["global.dist_bias.weight"]).transpose(1, 2)[:, :, None]
        self_bias = self.key_bias(torch.cat([ones2, node_mask], 1)) + dist_bias
        glob = self.cross(x, text, self_bias, "global")
        gs = self.head(glob, "global.head")
        global_logits = torch.cat([gs[:, :1], gs[:, 2:]], 1)

        # Decision: the local view logits moved onto their nodes (log-sum-exp), then fused.
        w = torch.sigmoid(self.head(torch.cat([glob[:, 0], local[:, 0]], 1), "decision.fuse"))[:, None]
        to_node = (view_to_node[:, None, :] == torch.arange(n)[None, :, None]) & (nav[:, None] > 0)
        lv = local_logits[:, 1:][:, None, :].expand(-1, n, -1)
        lv = torch.where(to_node, lv, torch.full_like(lv, MASKED_LOGIT))
        lse = torch.logsumexp(lv, 2)
        local_nodes = torch.where(to_node.any(2), lse, torch.zeros_like(lse))
        local_fused = torch.cat([local_logits[:, :1], local_nodes], 1)
        fused = global_logits * w + local_fused * (1 - w)
        selectable = (node_mask > 0) & (visited == 0)
        mask = torch.cat([torch.ones(b, 1, dtype=torch.bool), selectable], 1)
        logits = torch.where(mask, fused, torch.full_like(fused, MASKED_LOGIT))
        new_mem = (local[:, 1] + glob[:, 1]) * 0.5
        return logits, new_mem

    def iteration_loss(self, x, decisions):
        """The bench's loss: mean cross-entropy against the first candidate over the batch
        and `decisions` decisions of the same fixed walk."""
        b = x["tokens"].shape[0]
        n = x["node_mask"].shape[1]
        visited = int((x["node_visited"][0] > 0).sum())
        target = torch.full((b,), visited + 1, dtype=torch.long)
        text = self.encode_text(x["tokens"], x["text_mask"])
        mem = torch.zeros(b, self.h)
        loss = 0.0
        for _ in range(decisions):
            pano, pooled = self.encode_panorama(x["feats"], x["angles"], x["view_mask"])
            nodes = pooled[:, None].expand(b, n, self.h)
            logits, mem = self.step(text, pano, x["angles"], x["view_mask"], x["view_to_node"],
                                    nodes, x["node_mask"], x["node_visited"], x["node_steps"],
                                    x["node_dist"], mem)
            loss = loss + F.cross_entropy(logits, target, reduction="sum")
        return loss / (b * decisions)


def optimizer(params, opt):
    decay = [t for t in params.values() if t.dim() > 1]
    rest = [t for t in params.values() if t.dim() <= 1]
    return torch.optim.AdamW(
        [dict(params=decay, weight_decay=opt["weight_decay"]), dict(params=rest, weight_decay=0.0)],
        lr=opt["lr"], betas=(opt["beta1"], opt["beta2"]), eps=opt["eps"],
        foreach=True,
    )


def train_step(twin, params, optim, x, decisions, max_norm):
    optim.zero_grad(set_to_none=True)
    loss = twin.iteration_loss(x, decisions)
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(list(params.values()), max_norm) if max_norm else None
    optim.step()
    return loss, norm


def check(dir_, ref, x):
    """Repeats icod's reference iteration (dropout off): loss, gradients, norm, one step."""
    params = {k: t.requires_grad_(True) for k, t in load_file(os.path.join(dir_, "weights.safetensors")).items()}
    grads = load_file(os.path.join(dir_, "gradients.safetensors"))
    twin = Twin(ref["config"], params)
    twin.train = False
    count = sum(t.numel() for t in params.values())
    assert count == ref["parameters"], f"{count} parameters, icod has {ref['parameters']}"
    assert len(params) == ref["variables"]
    loss = twin.iteration_loss(x, ref["decisions"])
    loss.backward()
    largest = max(g.abs().max().item() for g in grads.values())
    worst, worst_name = 0.0, None
    for name, g in grads.items():
        got = params[name].grad
        assert got is not None, f"{name}: no gradient in PyTorch"
        scale = max(g.abs().max().item(), 1e-4 * largest)
        d = (got - g).abs().max().item() / scale
        if d > worst:
            worst, worst_name = d, name
    norm = math.sqrt(sum(float((params[k].grad.double() ** 2).sum()) for k in params))
    opt = ref["optimizer"]
    optim = optimizer(params, opt)
    if opt["max_grad_norm"]:
        torch.nn.utils.clip_grad_norm_(list(params.values()), opt["max_grad_norm"])
    optim.step()
    with torch.no_grad():
        after = twin.iteration_loss(x, ref["decisions"]).item()
    rel = lambda a, b: abs(a - b) / max(abs(b), 1e-30)
    return dict(
        loss_rel_diff=rel(loss.item(), ref["loss"]),
        grad_worst_rel_diff=worst,
        grad_worst_variable=worst_name,
        grad_norm_rel_diff=rel(norm, ref["grad_norm"]),
        loss_after_step_rel_diff=rel(after, ref["loss_after_step"]),
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", help="written by `icod bench step … --write-twin DIR`")
    ap.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default 1)")
    ap.add_argument("--seconds", type=float, default=5.0, help="time at least this long (≥ 3 iterations)")
    ap.add_argument("--no-check", action="store_true", help="time only")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    with open(os.path.join(a.dir, "twin.json")) as f:
        ref = json.load(f)
    x = load_file(os.path.join(a.dir, "inputs.safetensors"))
    out = dict(torch=torch.__version__, threads=a.threads, batch=ref["batch"],
               decisions=ref["decisions"], parameters=ref["parameters"])
    if not a.no_check:
        out["check"] = check(a.dir, ref, x)

    params = {k: t.requires_grad_(True) for k, t in load_file(os.path.join(a.dir, "weights.safetensors")).items()}
    twin = Twin(ref["config"], params)
    twin.train = True
    optim = optimizer(params, ref["optimizer"])
    max_norm = ref["optimizer"]["max_grad_norm"]
    train_step(twin, params, optim, x, ref["decisions"], max_norm)  # warm-up
    start, iterations = time.perf_counter(), 0
    while iterations < 3 or time.perf_counter() - start < a.seconds:
        train_step(twin, params, optim, x, ref["decisions"], max_norm)
        iterations += 1
    out["iterations"] = iterations
    out["ms_per_iteration"] = (time.perf_counter() - start) / iterations * 1e3
    if a.json:
        print(json.dumps(out, indent=2))
        return
    if "check" in out:
        c = out["check"]
        print(f"against icod (dropout off): loss {c['loss_rel_diff']:.2e}, worst gradient "
              f"{c['grad_worst_rel_diff']:.2e} ({c['grad_worst_variable']}), gradient norm "
              f"{c['grad_norm_rel_diff']:.2e}, loss after one AdamW step "
              f"{c['loss_after_step_rel_diff']:.2e} (relative)")
    print(f"PyTorch {torch.__version__}, {a.threads} thread(s): {out['ms_per_iteration']:.1f} ms "
          f"per training iteration at batch {ref['batch']}, {ref['decisions']} decisions "
          f"({iterations} iterations)")


if __name__ == "__main__":
    sys.exit(main())
