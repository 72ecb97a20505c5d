"""The CALF SAC update of `legnav bench learner --model calf --algo sac` in PyTorch, for the
speed comparison the README quotes. Same network (Table 2 of the paper: per-frame CNN 32/64/64,
k 7/5/3, stride 2, SAME zero padding, 64-d token, LayerNorm, 4x16 bias-free self-attention with
residual + LayerNorm, MLP 256-128; actor mu/log-sigma heads on the embedding; twin critics
256-128 on [embedding, action]), same update: target encoder + target critics at s', critic
loss trains critics + encoder, actor on the detached embedding, alpha, polyak on critics and
encoder. CPU, 2 threads by default.

    python bench/calf_sac_torch.py --batch 256 512 --seconds 5 --threads 2 [--rounds 5]

`bench/vs-pytorch.sh` alternates this script with `legnav bench learner` and prints the ratio.
"""
import argparse
import copy
import json
import math
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

RAYS, FRAMES, GLOBAL = 216, 3, 14


def same_pad(length, k, s):
    out = -(-length // s)
    total = max((out - 1) * s + k - length, 0)
    return total // 2, total - total // 2, out


class Calf(nn.Module):
    def __init__(self):
        super().__init__()
        self.convs = nn.ModuleList()
        self.pads = []
        c, length = 1, RAYS
        for f, k in zip([32, 64, 64], [7, 5, 3]):
            lo, hi, length = same_pad(length, k, 2)
            self.pads.append((lo, hi))
            self.convs.append(nn.Conv1d(c, f, k, stride=2))
            c = f
        self.token = nn.Linear(c * length, 64)
        self.token_norm = nn.LayerNorm(64, eps=1e-6)
        self.q = nn.Linear(64, 64, bias=False)
        self.k = nn.Linear(64, 64, bias=False)
        self.v = nn.Linear(64, 64, bias=False)
        self.o = nn.Linear(64, 64, bias=False)
        self.attn_norm = nn.LayerNorm(64, eps=1e-6)
        self.fc1 = nn.Linear(FRAMES * 64 + GLOBAL, 256)
        self.fc2 = nn.Linear(256, 128)

    def forward(self, obs):
        b = obs.shape[0]
        g = obs[:, :GLOBAL]
        x = obs[:, GLOBAL:].reshape(b * FRAMES, 1, RAYS)
        for conv, (lo, hi) in zip(self.convs, self.pads):
            x = F.relu(conv(F.pad(x, (lo, hi))))
        t = F.relu(self.token(x.flatten(1))).reshape(b, FRAMES, 64)
        t = self.token_norm(t)
        split = lambda y: y.reshape(b, FRAMES, 4, 16).transpose(1, 2)
        q, k, v = split(self.q(t)), split(self.k(t)), split(self.v(t))
        w = torch.softmax(q @ k.transpose(2, 3) / 4.0, dim=-1)
        ctx = (w @ v).transpose(1, 2).reshape(b, FRAMES, 64)
        t = self.attn_norm(t + self.o(ctx))
        h = torch.cat([t.flatten(1), g], 1)
        return F.relu(self.fc2(F.relu(self.fc1(h))))


class Actor(nn.Module):
    def __init__(self):
        super().__init__()
        self.mean = nn.Linear(128, 2)
        self.log_std = nn.Linear(128, 2)

    def sample(self, f):
        mu, log_std = self.mean(f), self.log_std(f).clamp(-20, 2)
        eps = torch.randn_like(mu)
        u = mu + log_std.exp() * eps
        a = torch.tanh(u)
        logp = (-0.5 * eps**2 - log_std - 0.5 * math.log(2 * math.pi) - torch.log(1 - a**2 + 1e-6)).sum(1, keepdim=True)
        return a, logp


def critic():
    return nn.Sequential(nn.Linear(130, 256), nn.ReLU(), nn.Linear(256, 128), nn.ReLU(), nn.Linear(128, 1))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--batch", type=int, nargs="+", default=[256])
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=1, help="timed windows; the reported rate is their median")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    results = []
    for b in a.batch:
        enc, actor = Calf(), Actor()
        critics = nn.ModuleList([critic(), critic()])
        t_enc, t_critics = copy.deepcopy(enc), copy.deepcopy(critics)
        log_alpha = torch.zeros(1, requires_grad=True)
        opt_c = torch.optim.Adam(critics.parameters(), lr=3e-4, eps=1e-5)
        opt_e = torch.optim.Adam(enc.parameters(), lr=3e-4, eps=1e-5)
        opt_a = torch.optim.Adam(actor.parameters(), lr=3e-4, eps=1e-5)
        opt_al = torch.optim.Adam([log_alpha], lr=1e-4, eps=1e-5)
        obs_len = GLOBAL + FRAMES * RAYS
        obs, nxt = torch.rand(b, obs_len), torch.rand(b, obs_len)
        act, rew, done = torch.rand(b, 2) * 2 - 1, torch.randn(b, 1), torch.zeros(b, 1)

        def step():
            alpha = log_alpha.exp().item()
            with torch.no_grad():
                tf = t_enc(nxt)
                a2, lp2 = actor.sample(tf)
                q = torch.min(*[c(torch.cat([tf, a2], 1)) for c in t_critics])
                target = rew + 0.99 * (1 - done) * (q - alpha * lp2)
            f = enc(obs)
            loss_c = sum(F.mse_loss(c(torch.cat([f, act], 1)), target) for c in critics) * 0.5 * 2
            opt_c.zero_grad(); opt_e.zero_grad()
            loss_c.backward()
            opt_c.step(); opt_e.step()
            fd = f.detach()
            a_pi, lp = actor.sample(fd)
            q_pi = torch.min(*[c(torch.cat([fd, a_pi], 1)) for c in critics])
            loss_a = (alpha * lp - q_pi).mean()
            opt_a.zero_grad()
            loss_a.backward()
            opt_a.step()
            loss_al = -(log_alpha * (lp.detach() - 1.0)).mean()
            opt_al.zero_grad(); loss_al.backward(); opt_al.step()
            with torch.no_grad():
                for tgt, src in ((t_critics, critics), (t_enc, enc)):
                    for pt, ps in zip(tgt.parameters(), src.parameters()):
                        pt.mul_(0.995).add_(ps, alpha=0.005)

        step()
        rounds, timed = [], 0
        for _ in range(max(a.rounds, 1)):
            n, start = 0, time.perf_counter()
            while n < 3 or time.perf_counter() - start < a.seconds:
                step()
                n += 1
            rounds.append(n / (time.perf_counter() - start))
            timed += n
        results.append({"algo": "sac", "batch": b, "grad_steps_per_s": statistics.median(rounds), "rounds": rounds, "timed": timed})
    print(json.dumps({"bench": "learner-torch", "torch": torch.__version__, "threads": a.threads, "results": results}))


if __name__ == "__main__":
    main()
