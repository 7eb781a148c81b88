"""The latent decoder ``D_theta``: grid features -> patch-embedding space, and its cosine loss."""

from __future__ import annotations

import hashlib
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["LatentDecoder", "cosine_loss"]


class LatentDecoder(nn.Module):
    """An MLP from grid latents to encoder embeddings (no positional encoding).

    ``num_layers`` linear layers; every one but the last is followed by LayerNorm and ReLU:
    ``in_dim -> hidden_dim -> ... -> hidden_dim -> out_dim``.

    Args:
        in_dim (int): latent size ``d`` (``HashGridMap.get_out_dim()``).
        out_dim (int): embedding size ``k`` of the patch encoder.
        hidden_dim (int): width of the hidden layers. Defaults to ``240``.
        num_layers (int): number of linear layers (>= 1). Defaults to ``3``.

    Keyword Args:
        init (str): ``"default"`` (PyTorch's ``nn.Linear`` initialisation) or ``"kaiming"``
            (Kaiming-normal weights for ReLU, zero biases, as the authors' release). Defaults to
            ``"default"``.
        device (torch.device, optional): device of the weights. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the weights. Defaults to ``None``.

    :meth:`paper` builds the paper's decoder (LayerNorm + ReLU, hidden 240; four hidden layers and
    Kaiming initialisation in the authors' release); the defaults here (three linear layers) and
    the recipes' smaller CPU settings are departures from it, named in their configs.

    Examples:
        >>> import torch
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> decoder = LatentDecoder(64, 768)
        >>> decoder(torch.zeros(2, 10, 64)).shape
        torch.Size([2, 10, 768])
        >>> len(decoder.fingerprint()), decoder.fingerprint() == LatentDecoder(64, 768).fingerprint()
        (16, False)
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden_dim: int = 240,
        num_layers: int = 3,
        *,
        init: str = "default",
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if init not in ("default", "kaiming"):
            raise ValueError(f"init must be 'default' or 'kaiming', got {init!r}.")
        for name, value in (("in_dim", in_dim), ("out_dim", out_dim), ("hidden_dim", hidden_dim)):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}.")
        if int(num_layers) < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}.")
        self.in_dim, self.out_dim = int(in_dim), int(out_dim)
        self.hidden_dim, self.num_layers = int(hidden_dim), int(num_layers)
        factory = {"device": device, "dtype": dtype}
        dims = [self.in_dim] + [self.hidden_dim] * (self.num_layers - 1) + [self.out_dim]
        layers: list[nn.Module] = []
        for i in range(self.num_layers):
            layers.append(nn.Linear(dims[i], dims[i + 1], **factory))
            if i < self.num_layers - 1:
                layers += [nn.LayerNorm(dims[i + 1], **factory), nn.ReLU()]
        self.net = nn.Sequential(*layers)
        if init == "kaiming":
            for layer in self.net:
                if isinstance(layer, nn.Linear):
                    nn.init.kaiming_normal_(layer.weight, nonlinearity="relu")
                    nn.init.zeros_(layer.bias)

    @classmethod
    def paper(
        cls,
        in_dim: int,
        out_dim: int,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> LatentDecoder:
        """The paper's decoder: four hidden layers of 240 (LayerNorm + ReLU), Kaiming-initialised.

        Examples:
            >>> d = LatentDecoder.paper(16, 384)
            >>> d.hidden_dim, d.num_layers, sum(isinstance(m, nn.LayerNorm) for m in d.net)
            (240, 5, 4)
        """
        return cls(in_dim, out_dim, 240, 5, init="kaiming", device=device, dtype=dtype)

    def forward(self, latents: Tensor) -> Tensor:
        """Decode ``[..., in_dim]`` latents into ``[..., out_dim]`` embeddings."""
        if latents.shape[-1] != self.in_dim:
            raise ValueError(
                f"latents must have last dimension {self.in_dim}, got shape {tuple(latents.shape)}."
            )
        return self.net(latents)

    @torch.no_grad()
    def cosine_loss_and_grad(
        self, latents: Tensor, unit_targets: Tensor, weight: Tensor, eps: float = 1e-8
    ) -> tuple[Tensor, Tensor]:
        """``sum_i w_i (1 - cos(D(z_i), y_i))`` and its gradient in the latents ``z``, weights fixed.

        One call of :meth:`cosine_objective`; build the objective once to evaluate many latents
        against the same targets (the K steps of an online map update).

        Args:
            latents (Tensor): ``[N, in_dim]`` latents.
            unit_targets (Tensor): ``[N, out_dim]`` targets divided by their norm (e.g.
                ``F.normalize(targets, dim=-1, eps=eps)``); a zero row counts as ``cos = 0``.
            weight (Tensor): ``[N]`` loss weight of each entry.
            eps (float): lower bound of the prediction norms. Defaults to ``1e-8``.

        Returns:
            tuple[Tensor, Tensor]: the scalar loss and its gradient ``[N, in_dim]``.

        Examples:
            >>> import torch
            >>> import torch.nn.functional as F
            >>> decoder = LatentDecoder(4, 3, hidden_dim=8).requires_grad_(False)
            >>> z, y, w = torch.randn(5, 4, requires_grad=True), torch.randn(5, 3), torch.ones(5)
            >>> loss, grad = decoder.cosine_loss_and_grad(z.detach(), F.normalize(y, dim=-1), w)
            >>> ref = (1 - F.cosine_similarity(decoder(z), y, dim=-1)).sum()
            >>> torch.allclose(loss, ref), torch.allclose(grad, torch.autograd.grad(ref, z)[0], atol=1e-6)
            (True, True)
        """
        return self.cosine_objective(unit_targets, weight, eps)(latents)

    @torch.no_grad()
    def cosine_objective(
        self, unit_targets: Tensor, weight: Tensor, eps: float = 1e-8
    ) -> Callable[[Tensor], tuple[Tensor, Tensor]]:
        """``z -> (sum_i w_i (1 - cos(D(z_i), y_i)), its gradient in z)`` for fixed targets and weights.

        The inner loop of fitting a map through a frozen decoder, written by hand: autograd's
        bookkeeping costs more than the arithmetic for a few hundred points on a CPU, and no
        autograd formula takes the shortcut below. It equals autograd's (``F.cosine_similarity``
        with the same ``eps``) up to rounding, and it never computes or touches a gradient of the
        decoder's weights.

        The last layer ``y = W h + b`` is never applied: ``cos`` needs only ``y . t = h . (W^T t)
        + b . t`` and ``|y|^2 = h^T (W^T W) h + 2 (W^T b) . h + |b|^2``, whose gradient in ``h``
        reuses ``(W^T W) h``. ``W^T t`` is computed once here and ``W^T W`` once per weight value,
        so the last layer costs one ``[N, hidden] x [hidden, hidden]`` product per call instead of
        two ``[N, hidden] x [hidden, out_dim]`` ones. Where that form could lose precision
        (``|y|^2`` under 2 % of ``|G|``'s largest row sum times ``|[h, 1]|^2``, ``G = [W, b]^T [W,
        b]``: its terms could cancel; trained and freshly initialised decoders stay above 6 %)
        the call takes the direct path instead. Against autograd on one CPU thread
        (``benchmarks/decoder_objective.py``): 1.8x faster for 41 points and 384-d targets, 2.4x
        for 768-d targets, 3.3x for 256 points.

        Args:
            unit_targets (Tensor): ``[N, out_dim]`` targets divided by their norm; a zero row
                counts as ``cos = 0``.
            weight (Tensor): ``[N]`` loss weight of each entry.
            eps (float): lower bound of the prediction norms. Defaults to ``1e-8``.

        Returns:
            Callable: ``[N, in_dim]`` latents to the scalar loss and its gradient ``[N, in_dim]``.

        Examples:
            >>> import torch
            >>> import torch.nn.functional as F
            >>> decoder = LatentDecoder(4, 3, hidden_dim=8).requires_grad_(False)
            >>> y, w = F.normalize(torch.randn(5, 3), dim=-1), torch.ones(5)
            >>> objective = decoder.cosine_objective(y, w)
            >>> z = torch.zeros(5, 4)
            >>> for _ in range(50):  # gradient descent on the latents alone
            ...     loss, grad = objective(z)
            ...     z -= 0.5 * grad
            >>> bool(objective(z)[0] < objective(torch.zeros(5, 4))[0])
            True
        """
        n = unit_targets.shape[0]
        if unit_targets.shape != (n, self.out_dim) or weight.shape != (n,):
            raise ValueError(
                f"unit_targets must be [N, {self.out_dim}] and weight [N], got "
                f"{tuple(unit_targets.shape)} and {tuple(weight.shape)}."
            )
        modules = list(self.net)
        hidden = [(modules[i], modules[i + 1]) for i in range(0, len(modules) - 1, 3)]
        last = modules[-1]
        if unit_targets.dtype != last.weight.dtype:
            raise ValueError(
                f"unit_targets must have the decoder's dtype {last.weight.dtype}, got "
                f"{unit_targets.dtype}."
            )
        width = last.in_features
        wb, gram, bound = self._last_layer_gram()
        # [W^T t, b . t] per entry: the prediction's dot with its target is [h, 1] . proj.
        proj = unit_targets @ wb
        proj_h = proj[:, :width]
        ones = proj.new_ones(n, 1)
        w = weight.reshape(-1, 1).to(proj.dtype)
        w_sum = w.sum()
        eps_sq = proj.new_tensor(eps * eps)
        tiny = torch.finfo(proj.dtype).tiny

        def direct(x: Tensor) -> tuple[Tensor, Tensor]:
            y = torch.addmm(last.bias, x, last.weight.t())
            norm_y = torch.linalg.vector_norm(y, dim=-1, keepdim=True)
            norm_c = norm_y.clamp_min(eps)  # as in F.cosine_similarity
            cos = (y * unit_targets).sum(-1, keepdim=True).div_(norm_c)
            # d/dy of -w cos = -(w / max(|y|, eps)) (t - cos * y / |y|), autograd's also where
            # the norm is clamped (y = 0 gives -w t / eps)
            grad = y.div_(norm_y.clamp_min_(tiny)).mul_(cos).sub_(unit_targets).mul_(w / norm_c)
            return cos, grad @ last.weight

        @torch.no_grad()
        def objective(latents: Tensor) -> tuple[Tensor, Tensor]:
            if latents.shape != (n, self.in_dim):
                raise ValueError(
                    f"latents must be [N, {self.in_dim}] with N = {n} (the targets), got "
                    f"{tuple(latents.shape)}."
                )
            x, saved = latents, []
            for linear, norm in hidden:
                a = torch.addmm(linear.bias, x, linear.weight.t())
                out, mean, rstd = torch.native_layer_norm(
                    a, norm.normalized_shape, norm.weight, norm.bias, norm.eps
                )
                x = out.relu_()
                saved.append((linear, norm, a, mean, rstd, x))
            xt = torch.cat([x, ones], 1)  # [h, 1]
            q = xt @ gram  # [W^T W h + W^T b, b . W h + |b|^2]
            sq = (q * xt).sum(-1, keepdim=True)  # |y|^2 = |W h + b|^2
            # Its rounding error is a few ulp of |xt|^T |gram| |xt| <= 50 * bound * |xt|^2: where
            # sq is under bound * |xt|^2 (its terms may cancel), or under eps^2 (a clamped norm),
            # take the direct path.
            scale = (xt * xt).sum(-1, keepdim=True)
            if bool(torch.lt(sq, torch.addcmul(eps_sq, scale, bound)).any()):
                cos, grad = direct(x)
            else:
                norm_y = sq.sqrt_()
                cos = (xt * proj).sum(-1, keepdim=True).div_(norm_y)
                # d/dh of -w cos = (w / |y|) (cos / |y| * (W^T W h + W^T b) - W^T t)
                grad = q[:, :width].mul(cos / norm_y).sub_(proj_h).mul_(w / norm_y)
            loss = w_sum - (w * cos).sum()
            for linear, norm, a, mean, rstd, out in reversed(saved):
                grad = torch.ops.aten.threshold_backward(grad, out, 0)
                grad = torch.ops.aten.native_layer_norm_backward(
                    grad,
                    a,
                    norm.normalized_shape,
                    mean,
                    rstd,
                    norm.weight,
                    norm.bias,
                    [True, False, False],
                )[0]
                grad = grad @ linear.weight
            return loss, grad

        return objective

    def _last_layer_gram(self) -> tuple[Tensor, Tensor, Tensor]:
        """The last layer's ``[W, b]`` (``[out_dim, hidden + 1]``, a detached copy), ``G = [W, b]^T
        [W, b]`` (``[hidden + 1]^2``) and 2 % of the largest row sum of ``|G|`` (so ``bound *
        |x|^2 >= |x|^T |G| |x| / 50``). Recomputed when the weights change: compared by value,
        dtype and device with the cached copy, so no in-place edit or move goes unseen."""
        last = self.net[-1]
        wb = torch.cat([last.weight, last.bias[:, None]], 1).detach()
        cache = getattr(self, "_gram_cache", None)
        if (
            cache is None
            or (cache[0].shape, cache[0].dtype, cache[0].device) != (wb.shape, wb.dtype, wb.device)
            or not torch.equal(cache[0], wb)
        ):
            gram = wb.t() @ wb
            cache = (wb, gram, gram.abs().sum(1).max() / 50.0)
            self._gram_cache = cache
        return cache

    def fingerprint(self) -> str:
        """16 hex digits of a SHA-256 over the architecture and the weights (name, dtype, bytes).

        Equal for equal weights on any device; any change of a weight or of the architecture
        changes it. Map files record it to check that a map matches its decoder.
        """
        h = hashlib.sha256()
        h.update(
            f"LatentDecoder(in={self.in_dim},out={self.out_dim},hidden={self.hidden_dim},"
            f"layers={self.num_layers})".encode()
        )
        for name, tensor in self.state_dict().items():
            t = tensor.detach().to("cpu").contiguous().reshape(-1)
            h.update(f"{name}:{t.dtype}:{tuple(tensor.shape)}".encode())
            h.update(t.view(torch.uint8).numpy().tobytes())
        return h.hexdigest()[:16]

    def extra_repr(self) -> str:
        return (
            f"in_dim={self.in_dim}, out_dim={self.out_dim}, hidden_dim={self.hidden_dim}, "
            f"num_layers={self.num_layers}"
        )


def cosine_loss(
    pred: Tensor, target: Tensor, mask: Tensor | None = None, eps: float = 1e-8
) -> Tensor:
    """Mean of ``1 - cos(pred, target)`` over the last dimension, over valid entries only.

    Args:
        pred (Tensor): ``[..., k]`` predictions.
        target (Tensor): ``[..., k]`` targets (broadcastable to ``pred``).
        mask (Tensor, optional): ``[...]`` bool, the entries that count. Defaults to ``None``
            (all). With no valid entry the loss is ``0`` (and still differentiable).
        eps (float): lower bound of the vector norms. Defaults to ``1e-8``.

    Returns:
        Tensor: the scalar loss.

    Examples:
        >>> import torch
        >>> pred = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
        >>> target = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
        >>> cosine_loss(pred, target).item(), cosine_loss(pred, target, torch.tensor([True, False])).item()
        (0.5, 0.0)
    """
    per_entry = 1.0 - F.cosine_similarity(pred, target, dim=-1, eps=eps)
    if mask is None:
        return per_entry.mean()
    if mask.shape != per_entry.shape:
        raise ValueError(
            f"mask must have shape {tuple(per_entry.shape)} (pred without its last dim), got "
            f"{tuple(mask.shape)}."
        )
    # where (not a product) so that NaN predictions at masked-out entries do not leak in.
    total = torch.where(mask, per_entry, torch.zeros_like(per_entry)).sum()
    return total / mask.sum().clamp_min(1).to(per_entry.dtype)
