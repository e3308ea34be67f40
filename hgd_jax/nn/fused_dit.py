"""The DiT score network's forward as ONE Pallas (Triton) kernel, for launch-bound sampling.

:func:`fused_apply_conditioned` computes exactly :func:`hgd_jax.nn.score_network.apply_conditioned`
for the ``"dit"`` backbone: gripper-point tokens -> token MLP (+ pos) -> ``cfg.depth``
adaLN-Zero blocks (affine-free layer norm, modulate, multi-head self-attention, gated
residual, layer norm, modulate, tanh-GELU MLP, gated residual) -> final layer norm +
modulate -> mean over tokens -> dense to 6.  All of that is one ``pallas_call`` with one
program per grasp (grid (B,)); only the gripper points ``rot @ pts + trans``, the
zero-padding of inputs / a few weights and the final ``[:, :6]`` slice run as plain JAX.

Padding (all with zeros, outside the kernel): tokens G -> GP = next power of two (>= 16),
padded keys get a large negative logit before the softmax, padded rows are left out of
the mean (which divides by the true G); point coordinates 3 -> 16 columns (with the first
token-MLP weight's rows); the final dense 6 -> 16 columns.  Blocks are unrolled; inside
a block, heads (q/k/v/out weight slices of the refs) and ``CHUNK``-wide slices of the MLP
hidden width are ``fori_loop``s (``scf.for`` in Triton: one copy of the body, so Triton
compiles in seconds rather than minutes), so no weight tile is larger than (width, CHUNK).

Precision: float32 in and out, float32 accumulation.  Dots use ``precision`` (default:
JAX's default matmul precision, which the Triton lowering maps to TF32 tensor-core dots
for float32; ``jax.lax.DotAlgorithmPreset.TF32_TF32_F32_X3`` gives 3xTF32, near float32;
``"highest"`` gives IEEE float32 FMA dots, which are slow).  Interpret mode (CPU tests)
computes in plain float32.
"""
from __future__ import annotations

import functools
import inspect
import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from hgd_jax import gripper

NUM_WARPS = 4  # Triton warps per program (one program per grasp)
NUM_STAGES = 1  # no software pipelining of the head / chunk loops (fewer registers)
CHUNK = 64  # max hidden-dimension chunk (token MLP and DiT MLP), columns
IN_COLS = 16  # point coordinates padded 3 -> 16 so the first dot is a legal tl.dot
OUT_COLS = 16  # final dense padded 6 -> 16
MIN_TOKENS = 16  # tl.dot needs every dim >= 16
MAX_TOKENS = 64  # compiled: padded token count (attention logits are (GP, GP) in registers)
MAX_WIDTH = 256  # compiled: token width D (activations (GP, D) live in registers)
LN_EPS = 1e-6  # as hgd_jax.nn.layers.layer_norm
_NEG = -1e30  # logit of a padded key


def _next_pow2(n: int) -> int:
    return 1 << max(0, (n - 1).bit_length())


def _is_pow2(n: int) -> bool:
    return n > 0 and n & (n - 1) == 0


def _padded_tokens(g: int) -> int:
    return max(MIN_TOKENS, _next_pow2(g))


def _chunk(n: int) -> int:
    """Largest power of two <= CHUNK dividing n (n itself when there is none >= 16)."""
    c = CHUNK
    while c >= MIN_TOKENS:
        if n % c == 0:
            return c
        c //= 2
    return n


def supported(cfg) -> bool:
    """Whether the compiled (Triton) kernel handles ``cfg``: DiT backbone, float32 compute,
    power-of-two width in [16, MAX_WIDTH], power-of-two head dim >= 16, padded tokens <=
    MAX_TOKENS, MLP hidden width divisible by a power-of-two chunk >= 16.  (Interpret mode
    needs only the first two.)"""
    if cfg.backbone != "dit" or jnp.dtype(cfg.compute_dtype) != jnp.float32:
        return False
    d, h = cfg.width, cfg.num_heads
    hd, hidden = d // h, cfg.mlp_ratio * d
    return (_is_pow2(d) and MIN_TOKENS <= d <= MAX_WIDTH and _is_pow2(hd) and hd >= 16
            and _padded_tokens(cfg.num_points) <= MAX_TOKENS
            and _is_pow2(_chunk(hidden)) and _chunk(hidden) >= 16)


def _layer_norm(x):
    """Affine-free layer norm over the last axis. (GP, D) -> (GP, D)."""
    mu = jnp.mean(x, axis=-1, keepdims=True)  # (GP, 1)
    xc = x - mu  # (GP, D)
    var = jnp.mean(xc * xc, axis=-1, keepdims=True)  # (GP, 1)
    return xc * jax.lax.rsqrt(var + LN_EPS)  # (GP, D)


def _silu(x):
    return x * jax.lax.logistic(x)


def _gelu_tanh(x):
    """jax.nn.gelu(x, approximate=True), written out."""
    return x * (0.5 * (1.0 + jnp.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * (x * x * x)))))


def _kernel(*refs, g, gp, d, heads, depth, hidden, precision):
    """One grasp: refs = inputs (see :func:`_pack`) then the (1, OUT_COLS) output."""
    tok_ref, tw0_ref, tb0_ref, tw1_ref, posb_ref = refs[:5]
    blocks = [refs[5 + 9 * i: 14 + 9 * i] for i in range(depth)]
    fmod_ref, fw_ref, fb_ref, o_ref = refs[5 + 9 * depth:]
    hd = d // heads
    tc, mc = _chunk(d), _chunk(hidden)
    f32 = jnp.float32

    def dot(a, b):
        return jnp.dot(a, b, precision=precision, preferred_element_type=f32)

    def dot_t(a, b):  # a @ b.T
        return jax.lax.dot_general(a, b, (((1,), (1,)), ((), ())), precision=precision,
                                   preferred_element_type=f32)

    def loop(n, body, init):  # scf.for in Triton: one copy of the body, not n
        return body(0, init) if n == 1 else jax.lax.fori_loop(0, n, body, init)

    def cols(ref, start, size):  # ref[:, start:start + size], start a multiple of size
        return ref[:, pl.ds(start, size)]

    def rows(ref, start, size):  # ref[start:start + size, :]
        return ref[pl.ds(start, size), :]

    # token MLP: silu(xg @ W0 + b0) @ W1 + b1 + pos, hidden width in chunks
    tok = tok_ref[...]  # (GP, 16)

    def token_chunk(c, x):
        h = _silu(dot(tok, cols(tw0_ref, c * tc, tc)) + cols(tb0_ref, c * tc, tc))  # (GP, tc)
        return x + dot(h, rows(tw1_ref, c * tc, tc))  # (GP, D)

    x = loop(d // tc, token_chunk, posb_ref[...])  # (GP, D); starts at pos + b1

    if gp > g:
        key_ok = jax.lax.broadcasted_iota(jnp.int32, (1, gp), 1) < g  # (1, GP)
        pool = jnp.where(jax.lax.broadcasted_iota(jnp.int32, (gp, 1), 0) < g, 1.0 / g, 0.0)  # (GP, 1)
    else:
        key_ok, pool = None, 1.0 / g
    scale = 1.0 / math.sqrt(hd)

    for mod_ref, wqkv, bqkv, wo, bo, w0, b0, w1, b1 in blocks:  # depth: unrolled
        sh1, sc1, g1, sh2, sc2, g2 = (mod_ref[:, j * d:(j + 1) * d] for j in range(6))  # 6 x (1, D)
        h = _layer_norm(x) * (1.0 + sc1) + sh1  # (GP, D)

        def head(a, x, h=h, wqkv=wqkv, bqkv=bqkv, wo=wo, g1=g1):
            q = dot(h, cols(wqkv, a * hd, hd)) + cols(bqkv, a * hd, hd)  # (GP, hd)
            k = dot(h, cols(wqkv, d + a * hd, hd)) + cols(bqkv, d + a * hd, hd)  # (GP, hd)
            v = dot(h, cols(wqkv, 2 * d + a * hd, hd)) + cols(bqkv, 2 * d + a * hd, hd)  # (GP, hd)
            s = dot_t(q, k) * scale  # (GP, GP)
            if key_ok is not None:
                s = jnp.where(key_ok, s, _NEG)  # (GP, GP) padded keys out
            e = jnp.exp(s - jnp.max(s, axis=-1, keepdims=True))  # (GP, GP)
            w = e / jnp.sum(e, axis=-1, keepdims=True)  # (GP, GP)
            return x + g1 * dot(dot(w, v), rows(wo, a * hd, hd))  # (GP, D) gated residual, per head

        x = loop(heads, head, x + g1 * bo[...])  # (GP, D)
        h = _layer_norm(x) * (1.0 + sc2) + sh2  # (GP, D)

        def mlp_chunk(c, x, h=h, w0=w0, b0=b0, w1=w1, g2=g2):
            z = _gelu_tanh(dot(h, cols(w0, c * mc, mc)) + cols(b0, c * mc, mc))  # (GP, mc)
            return x + g2 * dot(z, rows(w1, c * mc, mc))  # (GP, D) gated residual, per chunk

        x = loop(hidden // mc, mlp_chunk, x + g2 * b1[...])  # (GP, D)

    sh, sc = fmod_ref[:, :d], fmod_ref[:, d:2 * d]  # (1, D) x2
    h = _layer_norm(x) * (1.0 + sc) + sh  # (GP, D)
    y = dot(h, fw_ref[...])  # (GP, 16); mean(h) @ W == mean(h @ W)
    o_ref[...] = jnp.sum(y * pool, axis=0, keepdims=True) + fb_ref[...]  # (1, 16)


def _full_spec(shape):
    return pl.BlockSpec(block_shape=tuple(shape), index_map=lambda b, _n=len(shape): (0,) * _n)


def _compiler_kwargs() -> dict:
    """Triton compiler params / backend for whichever Pallas version is installed."""
    params = inspect.signature(pl.pallas_call).parameters
    kw = {}
    cp = None
    try:
        from jax.experimental.pallas import triton as plgpu
        cls = getattr(plgpu, "CompilerParams", None) or getattr(plgpu, "TritonCompilerParams")
        cp = cls(num_warps=NUM_WARPS, num_stages=NUM_STAGES)
    except (ImportError, AttributeError, TypeError):
        cp = dict(triton=dict(num_warps=NUM_WARPS, num_stages=NUM_STAGES))  # old Pallas
    if "compiler_params" in params:
        kw["compiler_params"] = cp
    if "backend" in params:
        kw["backend"] = "triton"
    return kw


def _pack(p_c, cond, rot, trans, cfg):
    """Kernel inputs and their BlockSpecs (plain JAX; zero padding, no copies of big weights)."""
    f32 = jnp.float32
    b, g, d = rot.shape[0], cfg.num_points, cfg.width
    gp = _padded_tokens(g)
    pts = jnp.asarray(gripper.gripper_points(g) * cfg.trans_scale, rot.dtype)  # (G, 3)
    xg = jnp.einsum("bij,gj->bgi", rot, pts) + trans[:, None, :]  # (B, G, 3) as model.py
    tok = jnp.pad(xg.astype(f32), ((0, 0), (0, gp - g), (0, IN_COLS - 3))).reshape(b * gp, IN_COLS)  # (B GP, 16)
    args = [tok]
    specs = [pl.BlockSpec(block_shape=(gp, IN_COLS), index_map=lambda i: (i, 0))]

    def full(a):
        a = jnp.asarray(a, f32)
        args.append(a)
        specs.append(_full_spec(a.shape))

    def per_grasp(a, width):
        a = jnp.asarray(a, f32)
        if a.ndim == 1:  # unbatched condition: every program reads row 0
            args.append(a.reshape(1, width))
            specs.append(pl.BlockSpec(block_shape=(1, width), index_map=lambda i: (0, 0)))
        else:
            args.append(jnp.broadcast_to(a.reshape(-1, width), (b, width)))
            specs.append(pl.BlockSpec(block_shape=(1, width), index_map=lambda i: (i, 0)))

    tk = p_c["token"]
    full(jnp.pad(jnp.asarray(tk["l0"]["w"], f32), ((0, IN_COLS - 3), (0, 0))))  # (16, D)
    full(tk["l0"]["b"].reshape(1, d))
    full(tk["l1"]["w"])  # (D, D)
    full(jnp.pad(p_c["pos"] + tk["l1"]["b"], ((0, gp - g), (0, 0))))  # (GP, D)
    for i in range(cfg.depth):
        bp = p_c["blocks"][f"b{i}"]
        at, ml = bp["attn"], bp["mlp"]
        per_grasp(cond["mods"][f"b{i}"], 6 * d)  # (B|1, 6D)
        full(at["qkv"]["w"])  # (D, 3D)
        full(at["qkv"]["b"].reshape(1, 3 * d))
        full(at["out"]["w"])  # (D, D)
        full(at["out"]["b"].reshape(1, d))
        full(ml["l0"]["w"])  # (D, hidden)
        full(ml["l0"]["b"].reshape(1, -1))
        full(ml["l1"]["w"])  # (hidden, D)
        full(ml["l1"]["b"].reshape(1, d))
    per_grasp(cond["final"], 2 * d)  # (B|1, 2D)
    fo = p_c["final"]["out"]
    full(jnp.pad(jnp.asarray(fo["w"], f32), ((0, 0), (0, OUT_COLS - 6))))  # (D, 16)
    full(jnp.pad(jnp.asarray(fo["b"], f32), (0, OUT_COLS - 6)).reshape(1, OUT_COLS))
    return args, specs


def fused_apply_conditioned(p_c, cond, rot, trans, cfg, *, interpret=None, precision=None):
    """:func:`hgd_jax.nn.score_network.apply_conditioned` (dit backbone) as one fused kernel. -> (B, 6) f32.

    rot (B, 3, 3), trans (B, 3) network units; cond from :func:`hgd_jax.nn.score_network.condition`
    with leaves (B, .) or unbatched.  ``interpret=None``: interpret mode unless the default
    backend is a GPU.  ``precision``: of the in-kernel dots (see the module docstring).
    """
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    if cfg.backbone != "dit" or jnp.dtype(cfg.compute_dtype) != jnp.float32:
        raise ValueError("fused_dit needs the 'dit' backbone in float32")
    if not interpret and not supported(cfg):
        raise ValueError(f"fused_dit's Triton kernel does not handle this config: {cfg}")
    b = rot.shape[0]
    if b == 0:
        return jnp.zeros((0, 6), jnp.float32)
    args, specs = _pack(p_c, cond, rot, trans, cfg)
    kernel = functools.partial(
        _kernel, g=cfg.num_points, gp=_padded_tokens(cfg.num_points), d=cfg.width,
        heads=cfg.num_heads, depth=cfg.depth, hidden=cfg.mlp_ratio * cfg.width, precision=precision)
    kw = {} if interpret else _compiler_kwargs()
    if "name" in inspect.signature(pl.pallas_call).parameters:
        kw["name"] = "fused_dit"
    out = pl.pallas_call(
        kernel,
        out_shape=jax.ShapeDtypeStruct((b, OUT_COLS), jnp.float32),
        grid=(b,),
        in_specs=specs,
        out_specs=pl.BlockSpec(block_shape=(1, OUT_COLS), index_map=lambda i: (i, 0)),
        interpret=interpret,
        **kw,
    )(*args)  # (B, 16)
    return out[:, :6]  # (B, 6)
