"""The on-line path of ``Predictor.predict``: one scene of a GRIP++ net, few ops.

At batch 1 the batch path's time was overhead more than arithmetic: a Polars query per
check, a collate and graph built for a batch of one, a forward per turn of
``eval_rotations`` (~3300 aten calls a scene in all, against ~360 here), and 24 checked
kernel calls per turn (their argument checks cost more than the GRU steps of a small
scene). This module computes the same forecast for one scene with:

* the scene's graph from the batch path's own function (:func:`scene_graph`), in the
  layout the graph product reads,
  and the trainable graphs of all blocks added to it in one op;
* every turn of ``eval_rotations`` in one pass: turns are rows like agents (the graph is
  the same for each turn, distances do not change), so one GEMM serves them all;
* the eval-mode constants (BatchNorm as scale / shift, the Seq2Seq ensemble's weights
  stacked over nets, permuted conv weights) computed once per set of weights;
* the fused C kernels of ``grip_lightning.models.fast`` called on data pointers, without
  ``native.call``'s checks: every buffer handed to them is allocated here, float32, at the
  sizes the kernel touches;
* the encoder's input products for all time steps in one GEMM per layer; each decoder
  layer above the first its input and recurrent products in one bmm; only the agents
  seen at the last observed step encoded and decoded (the forecasts ``predict`` returns).

Same function as ``GripPP.forward`` in eval mode, to float32 rounding
(tests/deploy/test_predictor_lean.py holds the two together); nets it does not cover
(:meth:`LeanGripPP.covers`) take the batch path.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from grip_lightning.data.graph import GraphConfig
from grip_lightning.models.fast import native
from grip_lightning.models.fast.ensemble import seq2seq_chunks
from grip_lightning.models.grip_pp import GripPP, last_observed_position
from grip_lightning.util.rotation import turn_xy


def scene_graph(pos: np.ndarray, present: np.ndarray, graph: GraphConfig) -> np.ndarray:
    """The batch path's graph (``GraphConfig.scene_adjacency``, the one implementation) of
    one scene whose slots are all real agents, transposed to (N_w, N_v, K)
    (``GraphOperation.prepare``'s order). pos: (N, 2) float32 scene-frame positions at the
    last observed step; present: (N,) bool."""
    adj = graph.scene_adjacency(pos[None], present[None], np.ones((1, len(pos)), dtype=bool))
    k, n, _ = adj.shape[1:]
    out = np.empty((n, n, k), dtype=np.float32)
    for j in range(k):  # matrix by matrix: 3x faster than one strided copy at 120 agents
        out[:, :, j] = adj[0, j].T
    return out


def _bn_affine(bn: nn.Module, channels: int) -> tuple[Tensor, Tensor]:
    """Eval-mode BatchNorm as x * scale + shift (the identity for no BatchNorm)."""
    if isinstance(bn, nn.Identity):
        return torch.ones(channels, dtype=torch.float32), torch.zeros(channels,
                                                                     dtype=torch.float32)
    scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
    return scale.contiguous(), (bn.bias.detach() - bn.running_mean * scale).contiguous()


def _turn(x: np.ndarray, y: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """``grip_pp._turn`` in float32 numpy: the same products and differences."""
    return _rotate(x, y, np.float32(math.cos(angle)), np.float32(math.sin(angle)))


_rotate = turn_xy  # (x, y) turned by the angle whose cosine and sine are c, s


def _any(value: Any) -> bool:
    return True


def _never(value: Any) -> bool:
    return False


def _off(value: Any) -> bool:
    return not value


#: every ``GripPPConfig`` setting, and the values this path computes. A new setting is not
#: covered until it is listed here (tests/deploy/test_predictor_lean.py checks that every
#: field is, and that each restriction sends the net to the batch path).
COVERS: dict[str, Callable[[Any], bool]] = {
    "history": _any, "future": _any, "input": _any, "batchnorm": _any, "residual": _any,
    "rnn": lambda v: v == "gru",  # the GRU kernel
    "num_blocks": _any, "temporal_kernel": _any, "hidden_channels": _any,
    "dropout": _any, "dropout_at": _any,  # eval mode: no dropout anywhere
    "decoder_residual": _any, "trainable_graph": _any, "graph_init": _any,
    "num_seq2seq": _any, "r": _any, "rnn_layers": _any, "hops": _any, "max_agents": _any,
    "position_scale": _any, "input_batchnorm": _any, "agent_types": _any,
    "relu_after_graph": _off,  # the block kernel fuses BatchNorm straight into the shift
    "heading_input": _off, "position_input": _off,  # channels this path does not build
    "size_input": _any,
    "canonical_frame": _any, "frame_sign": _any, "eval_rotations": _any,
    "agent_frame": lambda v: v == "scene",  # the per-agent turns are not built here
    "eval_mirror": _off,  # the mirrored passes are not built here
    "attention_layers": _any, "attention_heads": _any,  # the net's own attention modules
    "attention_dropout": _any,  # eval mode: no dropout
    "time_attention_layers": _any,
    "decoder_attention_layers": _off,  # the states' attention is not built here
    "backend": _any,  # the same function either way
}


class LeanGripPP:
    """A GRIP++ net's eval-mode constants, and its forward for one scene.

    Built from the net's current weights; :meth:`current` tells when to rebuild.
    """

    @staticmethod
    def covers(net: nn.Module) -> bool:
        """Whether this path computes ``net``'s forecast: a GripPP whose every setting is
        in :data:`COVERS` (an allow-list: a setting it does not list is not covered), in
        eval mode, float32 on the CPU, with running BatchNorm statistics and the C kernels
        built."""
        if not isinstance(net, GripPP) or net.training:
            return False
        # eval_rotations / eval_mirror may be changed on a built net (grip predict's flags)
        live = {**net.config.as_dict(), "eval_rotations": net.eval_rotations,
                "eval_mirror": net.eval_mirror}
        if any(not COVERS.get(key, _never)(value) for key, value in live.items()):
            return False
        tensors = [*net.parameters(), *net.buffers()]
        if any(t.is_floating_point() and (t.dtype != torch.float32 or t.device.type != "cpu")
               for t in tensors):
            return False  # the C kernels take float32 CPU memory
        if any(t.is_inference() for t in tensors):
            return False  # no version counter: changes to them could not be told
        bns = [net.input_bn, *(m for b in net.blocks for m in (b.bn_graph, b.bn_temporal))]
        if any(not isinstance(m, nn.Identity) and getattr(m, "running_var", None) is None
               for m in bns):
            return False  # BatchNorm without running statistics normalises by the batch
        return native.library() is not None

    def __init__(self, net: GripPP) -> None:
        lib = native.library()
        assert lib is not None
        self._lib = lib  # held: the kernels below are its functions
        self._gru_fn, self._bn_shift, self._bn_relu = (
            lib.gru_forward, lib.norm_drop_shift, lib.norm_add_relu)
        self._block_fn, self._block_work = lib.block_forward, lib.block_work_size
        self.net = net
        self.future = net.future
        self.velocity = net.input == "velocity"
        self.position_scale = net.position_scale
        self.k = net.k
        self.canonical = net.canonical_frame
        self.agent_types = net.agent_types
        self.size_input = net.size_input
        with torch.no_grad():
            self.lift_w = net.lift.weight.detach().contiguous()
            self.lift_b = net.lift.bias.detach().contiguous()
            self.blocks = [self._block(b) for b in net.blocks]
            gt = [b.graph.g_train for b in net.blocks]
            # (blocks, w, v, k): G_train in the graph product's order, sliced per scene
            self.g_train = torch.stack([g.detach().permute(2, 1, 0) for g in gt]).contiguous() \
                if gt and gt[0] is not None else None
            self._stack_seq2seq(list(net.seq2seq))
        self.max_agents = net.max_agents if net.trainable_graph else None
        # every parameter and buffer (where it is held, itself, its version and storage):
        # the constants above hold while each is still there, unchanged (``current``)
        held = [(d, name) for mod in net.modules() for d in (mod._parameters, mod._buffers)
                for name, t in d.items() if t is not None]
        self._holders, self._names = [d for d, _ in held], [name for _, name in held]
        self._tensors = [d[name] for d, name in held]
        self._versions = [t._version for t in self._tensors]
        self._ptrs = [t.data_ptr() for t in self._tensors]

    def current(self, net: nn.Module) -> bool:
        """Whether these constants are still ``net``'s: the same net in eval mode, the
        kernels still on (``native.set_enabled``), no eval-time switch this path does not
        compute turned on since (``eval_mirror``), no parameter or buffer replaced
        (``load_state_dict(assign=True)``), none changed in place (optimizer steps and
        ``load_state_dict`` bump its version, ``.data =`` moves its storage). A few
        microseconds: a fraction of a forward."""
        ts = self._tensors
        return (net is self.net and not net.training and not net.eval_mirror
                and native.library() is not None
                and all(map(operator.is_, map(dict.get, self._holders, self._names), ts))
                and [t._version for t in ts] == self._versions
                and [t.data_ptr() for t in ts] == self._ptrs)

    def _block(self, block: nn.Module) -> dict[str, Any]:
        conv, c = block.temporal, block.graph.channels
        s1, t1 = _bn_affine(block.bn_graph, c)
        s2, t2 = _bn_affine(block.bn_temporal, c)
        return {
            "w": block.graph.conv.weight.detach().contiguous(),
            "b": block.graph.conv.bias.detach().contiguous(),
            # fast.block.temporal_conv's GEMM on time-shifted columns (block j = offset j - k//2)
            "tw": conv.weight.detach().permute(0, 2, 1).reshape(conv.out_channels, -1)
            .contiguous(),
            "tb": conv.bias.detach().contiguous(), "kt": conv.kernel_size[0],
            "s1": s1, "t1": t1, "s2": s2, "t2": t2, "residual": block.residual, "c": c,
        }

    def _stack_seq2seq(self, nets: list[nn.Module]) -> None:
        """The ensemble's weights along a leading net dim S (``fast.seq2seq._StackedRNN``'s
        layout: the GRU's b_hr, b_hz folded into the input bias, b_hn apart)."""
        first = nets[0]
        self.s = len(nets)
        self.layers, self.hid = first.encoder.num_layers, first.encoder.hidden_size
        self.residual = first.decoder_residual
        self.enc = [_GruLayer([n.encoder for n in nets], k) for k in range(self.layers)]
        self.dec = [_GruLayer([n.decoder for n in nets], k) for k in range(self.layers)]
        self.head_w = torch.stack([n.head.weight.detach() for n in nets]).mT.contiguous()
        self.head_b = torch.stack([n.head.bias.detach() for n in nets])[:, None].contiguous()
        # the same weights packed for native.seq2seq_forward (gru_cell.c's layout): each
        # encoder layer, then each decoder layer, [W_ih^T, W_hh^T, b_i, b_hn]; the head
        self.sgemm = native.blas_sgemm()
        self.threads_local = native.blas_threads_local()  # None: the BLAS's own threading
        self.packed = torch.cat([t.reshape(-1) for layer in [*self.enc, *self.dec]
                                 for t in (layer.w_ih, layer.w_hh, layer.bias_i, layer.b_hn)]
                                + [self.head_w.reshape(-1), self.head_b.reshape(-1)])

    # -- the forward ------------------------------------------------------------------------
    def __call__(self, pos: np.ndarray, valid: np.ndarray, adj: np.ndarray, present: int,
                 rotations: int, agent_type: np.ndarray | None = None,
                 agent_size: np.ndarray | None = None) -> np.ndarray:
        """Forecast (present, F, 2) float32 in the scene frame, averaged over ``rotations``
        turns as ``GripPP.forward`` (in the scene's axis frame with ``canonical_frame``).

        pos: (N, Th, 2) float32 scene-frame history, 0 where invalid; valid: (N, Th) bool;
        adj: :func:`scene_graph`'s (N, N, K); the first ``present`` agents are those seen at
        the last observed step (the only ones decoded); agent_type: (N,) ids, read by a net
        with ``agent_types``; agent_size: (N, 2) length and width in metres, read by a net
        with ``size_input``.
        """
        n, th, _ = pos.shape
        if self.canonical:  # GripPP.forward's turn to the scene's axis: its function, its
            # float32 cosine and sine
            axis = self.net.frame_angle(torch.from_numpy(pos)[None],
                                        torch.from_numpy(valid)[None])
            cos, sin = np.float32(torch.cos(axis)[0]), np.float32(torch.sin(axis)[0])
            pos = np.stack(_rotate(pos[..., 0], pos[..., 1], cos, -sin), -1) \
                * valid[..., None].astype(np.float32)
        r = rotations
        rows = n * r  # agent-major: row i * r + j is agent i turned by turn j
        turned, feats = self._features(pos, valid, r, agent_type, agent_size)
        x = torch.from_numpy(feats.reshape(rows * th, -1))
        if not isinstance(self.net.input_bn, nn.Identity):
            x = self.net.input_bn(x.view(rows, th, -1)).view(rows * th, -1)
        h = F.linear(x, self.lift_w, self.lift_b)
        g = torch.from_numpy(adj)
        graphs = (g[None] + self.g_train[:, :n, :n]).reshape(len(self.blocks), n, -1) \
            if self.g_train is not None else g.reshape(1, n, -1).expand(len(self.blocks), -1, -1)
        nb = len(self.blocks)
        # attention reads every agent's block output
        attend = len(self.net.attention) + len(self.net.time_attention) > 0
        for i, (blk, gt) in enumerate(zip(self.blocks, graphs, strict=True)):
            # the last block's output is read for the decoded agents only: their rows
            last = i == nb - 1 and not attend
            h = self._block_forward(blk, h, gt, n, r, th, present if last else n)
        if attend:
            h = self._attention(h, turned, valid, n, r, th)
        if not nb or attend:
            h = h[: present * r * th]
        m = present * r  # the Seq2Seq rows: agents seen at the last step, every turn
        start = torch.from_numpy(feats[:present, :, -1, :2].reshape(m, 2)) if self.velocity \
            else torch.from_numpy(turned[:present, :, -1].reshape(m, 2)) / self.position_scale
        if self.sgemm is not None:
            pred = self._seq2seq(h, m, th, start)
        else:
            pred = self._seq2seq_in_steps(h, m, th, start)
        if self.velocity:
            anchor = torch.from_numpy(turned[:present, :, -1].reshape(m, 2))
            dec = (anchor + pred.cumsum(dim=0)).numpy()
        else:
            dec = (pred * self.position_scale).numpy()
        dec = dec.reshape(self.future, present, r, 2)
        if r == 1:
            out = dec[:, :, 0]
        else:  # each forecast turned back, summed in turn order, / k: GripPP.forward's order
            out = np.zeros((self.future, present, 2), np.float32)
            for j in range(r):
                bx, by = _turn(dec[:, :, j, 0], dec[:, :, j, 1], -(2 * math.pi * j / r))
                out = out + np.stack([bx, by], -1)
            out = out / np.float32(r)
        if self.canonical:
            out = np.stack(_rotate(out[..., 0], out[..., 1], cos, sin), -1)
        return np.ascontiguousarray(out.transpose(1, 0, 2))

    def _features(self, pos: np.ndarray, valid: np.ndarray, r: int,
                  agent_type: np.ndarray | None, agent_size: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
        """The turned history (N, r, Th, 2) and ``build_features`` of it (N, r, Th, 3),
        with ``context_features``' one-hot of the agent types and log(1 + size) after it
        (a size does not turn with the scene)."""
        n, th, _ = pos.shape
        mask = valid.astype(np.float32)[:, None, :, None]
        if r == 1:
            turned = pos[:, None]
        else:
            turned = np.empty((n, r, th, 2), np.float32)
            for j in range(r):
                tx, ty = _turn(pos[..., 0], pos[..., 1], 2 * math.pi * j / r)
                turned[:, j, :, 0], turned[:, j, :, 1] = tx, ty
            turned *= mask
        at = self.agent_types
        feats = np.empty((n, r, th, 3 + at + 2 * self.size_input), np.float32)
        if at:
            if agent_type is None:
                raise ValueError("agent_types > 0 needs the agent_type input")
            ids = np.arange(1, at + 1)
            onehot = (np.asarray(agent_type)[:, None] == ids).astype(np.float32)
            feats[..., 3:3 + at] = onehot[:, None, None, :] * mask
        if self.size_input:
            if agent_size is None:
                raise ValueError("size_input is on: the forward needs agent_size")
            # torch's float32 log1p: the batch path's very values
            size = torch.log1p(torch.from_numpy(np.asarray(agent_size, np.float32))
                               .clamp_min(0)).numpy()
            feats[..., 3 + at:] = size[:, None, None, :] * mask
        if self.velocity:
            both = (valid[:, 1:] & valid[:, :-1]).astype(np.float32)[:, None, :, None]
            feats[:, :, 0, :2] = 0.0
            feats[:, :, 1:, :2] = (turned[:, :, 1:] - turned[:, :, :-1]) * both
        else:
            feats[..., :2] = turned * mask / np.float32(self.position_scale)
        feats[..., 2] = mask[..., 0]
        return turned, feats

    def _block_forward(self, blk: dict[str, Any], h: Tensor, gt: Tensor, n: int, r: int,
                       th: int, out_agents: int) -> Tensor:
        """``GraphConvBlock`` in eval mode on rows (agent, turn) x Th, channels last; the
        output for the first ``out_agents`` agents: one C call (``block_forward``, its
        products through MKL's sgemm_, the agents split over the threads) where that is
        known, else op by op."""
        c, k, kt = blk["c"], self.k, blk["kt"]
        if self.sgemm is not None:
            big = out_agents * r * th
            out = torch.empty(big, c, dtype=torch.float32)
            work = torch.empty(self._block_work(n, r, th, c, k, kt), dtype=torch.float32)
            # raw pointers, as the kernels above: every size is this function's own
            self._block_fn(self.sgemm, self.threads_local, h.data_ptr(), blk["w"].data_ptr(),
                           blk["b"].data_ptr(), gt.data_ptr(), blk["s1"].data_ptr(),
                           blk["t1"].data_ptr(), blk["tw"].data_ptr(), blk["tb"].data_ptr(),
                           blk["s2"].data_ptr(), blk["t2"].data_ptr(),
                           h.data_ptr() if blk["residual"] else None, out.data_ptr(),
                           work.data_ptr(), n, r, th, h.shape[-1], c, k, kt, out_agents,
                           self.block_threads(n))
            return out
        return self._block_in_steps(blk, h, gt, n, r, th, out_agents)

    def block_threads(self, agents: int) -> int:
        """Threads ``block_forward`` splits a block's agents over: torch's, at most one
        per agent."""
        return max(1, min(torch.get_num_threads(), agents))

    def _block_in_steps(self, blk: dict[str, Any], h: Tensor, gt: Tensor, n: int, r: int,
                        th: int, out_agents: int) -> Tensor:
        """``_block_forward`` as torch calls and the block kernels, op by op."""
        c, k, kt = blk["c"], self.k, blk["kt"]
        y = F.linear(h, blk["w"], blk["b"])  # (rows*Th, K*C), per row (t, k, c)
        # (v, k) x (turn, t, c): one product with the scene's graph serves every turn
        y = y.view(n, r, th, k, c).permute(0, 3, 1, 2, 4).reshape(n * k, r * th * c)
        big = out_agents * r * th
        z = torch.mm(gt[:out_agents], y).view(big, c)  # rows (w, turn, t)
        cols = torch.empty(big, kt * c, dtype=torch.float32)
        # BatchNorm, then the kt time-shifted copies the temporal conv reads (0 outside)
        self._bn_shift(z.data_ptr(), blk["s1"].data_ptr(), blk["t1"].data_ptr(), None,
                       cols.data_ptr(), big, th, c, kt)
        u = F.linear(cols, blk["tw"], blk["tb"])
        out = torch.empty(big, c, dtype=torch.float32)
        self._bn_relu(u.data_ptr(), blk["s2"].data_ptr(), blk["t2"].data_ptr(),
                      h.data_ptr() if blk["residual"] else None, out.data_ptr(), big, c)
        return out

    def _attention(self, h: Tensor, turned: np.ndarray, valid: np.ndarray, n: int, r: int,
                   th: int) -> Tensor:
        """The net's ``AgentAttention`` layers on rows (agent, turn) x Th, each turn a
        scene of its own (as the batch path's eval-time turns are), then its
        ``TimeAttention`` layers: the modules themselves, on the rows reordered turn-major,
        and back."""
        c = h.shape[-1]
        x = h.view(n, r, th, c).transpose(0, 1).reshape(r * n, th, c)
        seen_r = torch.from_numpy(valid).expand(r, n, th)
        # where each agent was last seen, in each turn: the batch path's anchor
        anchor = last_observed_position(torch.from_numpy(turned).transpose(0, 1), seen_r)
        anchor = anchor.reshape(r * n, 2)
        mask = torch.ones(r, n, dtype=torch.bool)
        rows = torch.arange(r * n)
        for layer in self.net.attention:
            x = layer(x, anchor, seen_r, mask, rows)
        for layer in self.net.time_attention:
            x = layer(x, seen_r.reshape(r * n, th))
        return x.view(r, n, th, c).transpose(0, 1).reshape(n * r * th, c)

    def _seq2seq(self, h: Tensor, m: int, th: int, start: Tensor) -> Tensor:
        """``_encode`` then ``_decode`` as one C call (``native.seq2seq_forward``): the
        nets' rows cut into ``seq2seq_chunks`` parts, the BLAS on one thread in each
        (``threads_local``). (F, m, 2)."""
        threads = torch.get_num_threads()
        chunks = seq2seq_chunks(m, self.s, threads)
        c = h.shape[-1]
        _, work = native.seq2seq_sizes(m, th, c, self.hid, self.layers, self.s, chunks)
        buf = torch.empty(work + (self.s + 1) * self.future * m * 2, dtype=torch.float32)
        preds = buf[work: work + self.s * self.future * m * 2]
        out = buf[work + self.s * self.future * m * 2:]
        native.call("seq2seq_forward", self.sgemm, self.threads_local, h, start.contiguous(),
                    self.packed, preds, out, buf[:work], m, th, c, self.hid, self.layers,
                    self.s, self.future, int(self.residual), chunks, threads)
        return out.view(self.future, m, 2)

    def _seq2seq_in_steps(self, h: Tensor, m: int, th: int, start: Tensor) -> Tensor:
        """``_seq2seq`` where no BLAS sgemm is known: its products as torch calls, step by
        step, the gates on the GRU kernel. (F, m, 2)."""
        hid, s = self.hid, self.s
        # the GRU kernel's rz / ghn / n outputs (unused: they are for a backward), and a
        # zero block: the all-zero initial state and its product with W_hh
        work = torch.empty(s * m * 4 * hid, dtype=torch.float32)
        zeros = torch.zeros(m * 3 * hid, dtype=torch.float32)
        wp = work.data_ptr()
        ptrs = (wp, wp + s * m * 2 * hid * 4, wp + s * m * 3 * hid * 4, zeros.data_ptr())
        return self._decode(self._encode(h, m, th, ptrs), m, start, ptrs)

    def _gru(self, layer: _GruLayer, gi: int, ss_gi: int, gh: int, ss_gh: int, h: int,
             ss_h: int, out: int, work: tuple[int, int, int, int], m: int) -> None:
        """One GRU step of all S nets, on data pointers (``gru_cell.c``): out (S, m, H)
        contiguous, may be ``h`` itself (each element is read before it is written);
        ``work``: the kernel's rz / ghn / n outputs and a zero block (the all-zero state)."""
        self._gru_fn(gi, ss_gi, gh, ss_gh, layer.bias_i_ptr, layer.b_hn_ptr, h, ss_h, out,
                     work[0], work[1], work[2], self.s, m, self.hid, work[3])

    def _encode(self, h: Tensor, m: int, th: int, work: tuple[int, int, int, int]
                ) -> list[Tensor]:
        """Each encoder layer's last state (S, m, H), the layers one after another, the
        input projection of all Th steps one GEMM."""
        s, hid, f32 = self.s, self.hid, 4
        split = torch.get_num_threads() > 1
        # (Th*m, C): each step's rows contiguous, the same input for every net
        x = h.view(m, th, -1).transpose(0, 1).reshape(th * m, -1)
        last = []
        step_gi, step_h = m * 3 * hid, m * hid  # per-net sizes of one step
        for layer in self.enc:
            if x.dim() == 3:  # (S, Th*m, H): each net's own input
                gi = _bmm(x, layer.w_ih, layer.w_ih2, split)
            elif split:  # one GEMM per net, each over all threads (S = 3 do not share 2)
                gi = torch.empty(s, th * m, 3 * hid, dtype=torch.float32)
                for j in range(s):
                    torch.mm(x, layer.w_ih[j], out=gi[j])
            else:
                gi = torch.bmm(x.expand(s, -1, -1), layer.w_ih)
            # gi (S, Th*m, 3H): step t at rows t*m..
            outs = torch.empty(th, s, m, hid, dtype=torch.float32)
            gp, op = gi.data_ptr(), outs.data_ptr()
            for t in range(th):
                out = op + t * s * step_h * f32
                if t == 0:  # the zero state: gh and h read the zero block, stride 0
                    self._gru(layer, gp, th * step_gi, work[3], 0, work[3], 0, out, work, m)
                    continue
                gh = _bmm(outs[t - 1], layer.w_hh, layer.w_hh2, split)
                self._gru(layer, gp + t * step_gi * f32, th * step_gi, gh.data_ptr(), step_gi,
                          out - s * step_h * f32, step_h, out, work, m)
            last.append(outs[th - 1])
            if len(last) < len(self.enc):  # the next layer's input
                x = outs.transpose(0, 1).reshape(s, th * m, hid)
        return last

    def _decode(self, states: list[Tensor], m: int, start: Tensor,
                work: tuple[int, int, int, int]) -> Tensor:
        """The ensemble's autoregressive decoders from the encoder's ``states`` (S, m, H),
        averaged over the nets: (F, m, 2).

        Layer k > 0 reads [h_{k-1} at this step; h_k at the last] from one (2S, m, H)
        buffer, so its input and recurrent products are one bmm against [W_ih; W_hh]; each
        step's kernel writes its new state in place there.
        """
        s, hid, f32 = self.s, self.hid, 4
        split = torch.get_num_threads() > 1
        n_layers = self.layers
        step_g, step_h = m * 3 * hid, m * hid
        # pairs[k - 1] = [h_{k-1}; h_k] for k >= 1; a layer-0-only decoder keeps h_0 alone
        pairs = [torch.cat([states[k - 1], states[k]]) for k in range(1, n_layers)]
        h0 = pairs[0][:s] if pairs else states[0].clone()
        prev = start.expand(s, m, 2)
        outs = []
        for _ in range(self.future):
            layer = self.dec[0]
            gi = torch.bmm(prev, layer.w_ih)  # 2 input channels: no split pays
            gh = _bmm(h0, layer.w_hh, layer.w_hh2, split)
            self._gru(layer, gi.data_ptr(), step_g, gh.data_ptr(), step_g, h0.data_ptr(),
                      step_h, h0.data_ptr(), work, m)
            top = h0
            for k in range(1, n_layers):
                layer, pair = self.dec[k], pairs[k - 1]
                g = torch.bmm(pair, layer.w_cat)  # (2S, m, 3H): [gi; gh]
                gp, mine = g.data_ptr(), pair.data_ptr() + s * step_h * f32
                self._gru(layer, gp, step_g, gp + s * step_g * f32, step_g, mine, step_h, mine,
                          work, m)
                top = pair[s:]
                if k + 1 < n_layers:  # the next layer's input
                    pairs[k][:s].copy_(top)
            out = torch.baddbmm(self.head_b, top, self.head_w)
            prev = prev + out if self.residual else out
            outs.append(prev)
        return torch.stack(outs, 1).mean(dim=0)


def _bmm(x: Tensor, w: Tensor, w2: Tensor, split: bool) -> Tensor:
    """``torch.bmm(x, w)`` for x (S, m, K); ``split`` (more than one thread): each net's rows
    in two halves against ``w2`` (each net's matrix twice), so that 2S even products share
    the threads rather than S = 3 (2 + 1 on two threads; ``fast.seq2seq._bmm``)."""
    s, m, k = x.shape
    if not split or m % 2 or not x.is_contiguous():
        return torch.bmm(x, w)
    return torch.bmm(x.view(2 * s, m // 2, k), w2).view(s, m, w.shape[-1])


class _GruLayer:
    """One GRU layer of the S nets, stacked: W_ih^T, W_hh^T (S, In / H, 3H), each twice
    (``_bmm``), [W_ih^T; W_hh^T] (2S, H, 3H) when In = H, the input bias with b_hr, b_hz
    folded in and b_hn apart (the kernel's layout), and their data pointers."""

    def __init__(self, rnns: list[nn.Module], layer: int) -> None:
        def cat(name: str) -> Tensor:
            return torch.stack([getattr(r, f"{name}_l{layer}").detach() for r in rnns])

        hid = rnns[0].hidden_size
        b_ih, b_hh = cat("bias_ih"), cat("bias_hh")
        self.w_ih = cat("weight_ih").mT.contiguous()
        self.w_hh = cat("weight_hh").mT.contiguous()
        self.w_ih2 = self.w_ih.repeat_interleave(2, dim=0)
        self.w_hh2 = self.w_hh.repeat_interleave(2, dim=0)
        self.w_cat = torch.cat([self.w_ih, self.w_hh]) if self.w_ih.shape[1] == hid else None
        self.bias_i = (b_ih + torch.cat([b_hh[:, : 2 * hid], torch.zeros_like(b_hh[:, 2 * hid:])],
                                        1)).contiguous()
        self.b_hn = b_hh[:, 2 * hid:].contiguous()
        self.bias_i_ptr, self.b_hn_ptr = self.bias_i.data_ptr(), self.b_hn.data_ptr()
