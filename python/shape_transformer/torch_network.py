"""MODEL-SPEC.md's network in PyTorch: nn.Modules whose parameter names are the
spec's tensor names, so that `model.load_state_dict(st.to_torch_state_dict(m))`
loads a model trained by shape-transformer and `st.from_torch_state_dict(m, sd)`
takes the weights back (docs/PYTHON.md).

It is written the way a PyTorch user would write the network (XCA in the usual
XCiT form with F.normalize over tokens), not by translating the C++ engine:
scripts/torch_reference.py uses it as the independent check of the spec.
Format 2's linear basis and the disentangled variant's expression MLP are not
part of it: a format-2 model's network is the residual over its basis.
"""
import torch
import torch.nn as nn
import torch.nn.functional as F


class MLP4(nn.ModuleList):
    """Linear GELU Linear GELU Linear GELU Linear; parameters prefix.0 ... prefix.3."""

    def __init__(self, inp, width, out):
        super().__init__([nn.Linear(inp, width), nn.Linear(width, width), nn.Linear(width, width),
                          nn.Linear(width, out)])

    def forward(self, x):
        for i, layer in enumerate(self):
            x = layer(x)
            if i < 3:
                x = F.gelu(x, approximate="tanh")
        return x


class XCA(nn.Module):
    def __init__(self, width, heads):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.temperature = nn.Parameter(torch.ones(heads))
        self.proj = nn.Linear(width, width)

    def forward(self, x, attn=None):  # x: (N, w); attn: a context's (H, dh, dh), else the set's own
        n, w = x.shape
        qkv = self.qkv(x).reshape(n, 3, self.heads, w // self.heads).permute(1, 2, 3, 0)  # 3, H, dh, N
        q, k, v = qkv[0], qkv[1], qkv[2]
        if attn is None:
            q = F.normalize(q, dim=-1)  # over tokens, max(norm, 1e-12)
            k = F.normalize(k, dim=-1)
            attn = (q @ k.transpose(-2, -1)) * self.temperature.view(-1, 1, 1)  # H, dh, dh
            attn = attn.softmax(dim=-1)
        self.last_attn = attn
        out = (attn @ v).permute(2, 0, 1).reshape(n, w)  # O[n, i] = sum_j A[i, j] V[n, j]
        return self.proj(out)


class XCiTBlock(nn.Module):
    def __init__(self, width, heads, ratio, eps, style):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, eps=eps)
        self.attn = XCA(width, heads)
        self.gamma1 = nn.Parameter(torch.ones(width))
        self.norm3 = nn.LayerNorm(width, eps=eps)
        self.lpi = nn.ModuleList([nn.Linear(width, width), nn.Linear(width, width)])
        self.gamma3 = nn.Parameter(torch.ones(width))
        self.norm2 = nn.LayerNorm(width, eps=eps)
        self.mlp = nn.ModuleList([nn.Linear(width, ratio * width), nn.Linear(ratio * width, width)])
        self.gamma2 = nn.Parameter(torch.ones(width))
        if style:
            self.style = nn.Linear(width, width)

    def forward(self, x, attn=None):
        x = x + self.gamma1 * self.attn(self.norm1(x), attn)
        x = x + self.gamma3 * self.lpi[1](F.gelu(self.lpi[0](self.norm3(x)), approximate="tanh"))
        x = x + self.gamma2 * self.mlp[1](F.gelu(self.mlp[0](self.norm2(x)), approximate="tanh"))
        return x


class Encoder(nn.Module):
    def __init__(self, c):
        super().__init__()
        w = c["width"]
        self.position = MLP4(3, w, w)
        self.offset = MLP4(3, w, w)
        self.merge = nn.Linear(2 * w, w)
        self.query = nn.Parameter(torch.zeros(w))
        self.blocks = nn.ModuleList([XCiTBlock(w, c["heads"], c["mlp_ratio"], c["layer_norm_eps"], False)
                                     for _ in range(c["encoder_blocks"])])
        self.norm = nn.LayerNorm(w, eps=c["layer_norm_eps"])
        self.code = nn.Linear(w, c["code_size"])

    def forward(self, p, o):
        t = self.merge(torch.cat([self.position(p), self.offset(o)], dim=1))
        x = torch.cat([self.query[None, :], t], dim=0)  # the query token first
        for b in self.blocks:
            x = b(x)
        return self.code(self.norm(x[0]))


class Decoder(nn.Module):
    def __init__(self, c):
        super().__init__()
        w = c["width"]
        self.position = MLP4(3, w, w)
        self.style = nn.ModuleList([nn.Linear(c["code_size"], w)] + [nn.Linear(w, w) for _ in range(3)])
        self.blocks = nn.ModuleList([XCiTBlock(w, c["heads"], c["mlp_ratio"], c["layer_norm_eps"], True)
                                     for _ in range(c["decoder_blocks"])])
        self.norm = nn.LayerNorm(w, eps=c["layer_norm_eps"])
        self.offset = MLP4(w, w, 3)

    def forward(self, z, p, context=None):
        """context: every block's attention from decoding a context set (MODEL-SPEC
        "Decoding against a context"); None: the points are their own context."""
        s = z
        for layer in self.style:
            s = F.relu(layer(s))
        t = self.position(p)
        for i, b in enumerate(self.blocks):
            t = t * b.style(s)
            t = b(t, None if context is None else context[i])
        return self.offset(self.norm(t))

    def context(self, z, p):
        self.forward(z, p)
        return [b.attn.last_attn for b in self.blocks]


class ShapeTransformer(nn.Module):
    def __init__(self, config):
        super().__init__()
        self.config = config
        self.encoder = Encoder(config)
        self.decoder = Decoder(config)
        self.register_buffer("center", torch.tensor(config["position_center"], dtype=torch.float32))
        self.pscale = float(config["position_scale"])
        self.oscale = float(config["offset_scale"])

    def encode(self, positions, offsets):
        return self.encoder((positions - self.center) / self.pscale, offsets / self.oscale)

    def decode(self, code, positions, context=None):
        return self.oscale * self.decoder(code, (positions - self.center) / self.pscale, context)

    def decoder_context(self, code, positions):
        return self.decoder.context(code, (positions - self.center) / self.pscale)

    def loss(self, ep, eo, dp, do):
        z = self.encode(ep, eo)
        raw = self.decoder(z, (dp - self.center) / self.pscale)
        return ((raw - do / self.oscale) ** 2).mean()
