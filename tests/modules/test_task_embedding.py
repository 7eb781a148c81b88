import pytest
import torch
from tensordict import TensorDict

from sbp_rl.modules.policy.task_embedding import (
    CommandEmbedding,
    TaskEmbedding,
    make_task_embedding_module,
)


def test_task_embedding_shapes_and_range_check():
    emb = TaskEmbedding(3, 8)
    assert emb(torch.tensor([0, 2, 1])).shape == (3, 8) and emb.get_out_dim() == 8
    assert emb(torch.tensor([[0, 1], [2, 2]])).shape == (2, 2, 8)
    with pytest.raises(IndexError, match=r"\[0, 2\]"):
        emb(torch.tensor([3]))
    with pytest.raises(IndexError, match=r"\[0, 2\]"):
        emb(torch.tensor([-1]))
    with pytest.raises(ValueError, match="integer"):
        emb(torch.tensor([0.0]))


def test_command_embedding_from_text_encoder():
    seen = []

    def text_encoder(texts):
        seen.append(list(texts))
        return torch.stack([torch.arange(4.0) * len(t) for t in texts])

    commands = ["pick the red cube", "open the drawer", "go"]
    emb = CommandEmbedding.from_text_encoder(text_encoder, commands, dim=5)
    assert seen == [commands]  # encoded once, at construction
    assert "table" in emb.state_dict() and "table" not in dict(emb.named_parameters())
    torch.testing.assert_close(emb.table[1], torch.arange(4.0) * len(commands[1]))
    out = emb(torch.tensor([2, 0]))
    torch.testing.assert_close(out[0], emb.proj(emb.table[2]))
    out.sum().backward()
    assert emb.proj.weight.grad is not None


def test_command_embedding_from_table_and_errors():
    table = torch.randn(4, 6)
    emb = CommandEmbedding(table, dim=3)
    assert emb(torch.tensor([3])).shape == (1, 3)
    with pytest.raises(IndexError, match=r"\[0, 3\]"):
        emb(torch.tensor([4]))
    with pytest.raises(ValueError, match=r"\[num_tasks, k\]"):
        CommandEmbedding(torch.randn(6), dim=3)
    with pytest.raises(ValueError, match=r"must return \[2, k\]"):
        CommandEmbedding.from_text_encoder(lambda t: torch.zeros(3, 4), ["a", "b"], 3)


def test_task_embedding_module_keys():
    module = make_task_embedding_module(TaskEmbedding(3, 4))
    assert module.in_keys == [("extra", "task_id")] and module.out_keys == ["task_embedding"]
    td = TensorDict({"extra": {"task_id": torch.tensor([1, 2])}}, [2])
    assert module(td)["task_embedding"].shape == (2, 4)


def test_command_embedding_with_the_project_text_encoder():
    from sbp_rl.modules.encoders.text import TextEncoder

    text = TextEncoder()
    emb = CommandEmbedding.from_text_encoder(text, ["pick the red cube", "open the drawer"], 8)
    assert emb.table.shape == (2, text.embed_dim)
    assert emb(torch.tensor([0, 1, 1])).shape == (3, 8)
