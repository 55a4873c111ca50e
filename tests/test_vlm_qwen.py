"""Qwen2.5-VL hidden states (the paper's VLM row): inputs as its processor makes them, offline folders."""

import pytest
import torch

from drivelaw.models.vlm_features import build_vlm_features
from drivelaw.models.vlm_qwen import QWEN_PRESETS, Qwen25VLHiddenStates, build_qwen_config, patchify
from test_action_models import check_feature_source, history


def test_tiny_qwen_hidden_states_have_one_token_per_merged_patch():
    source = build_vlm_features("tiny-qwen2.5-vl", layers=[1, 3])
    assert isinstance(source, Qwen25VLHiddenStates) and source.feature_dims == (64, 64)
    ids = source.input_ids(frames=3)
    # 32x64 frames, 8x8 patches merged 2x2: 2 x 4 image tokens per frame between vision start / end
    assert ids.count(151) == 3 * 8 and ids.count(153) == 3 and len(ids) == 3 * (8 + 2) + 4
    features = source(history(frames=3))
    assert features[0].shape == (2, len(ids), 64)
    torch.testing.assert_close(source(history(frames=3)[:1])[0], features[0][:1])  # samples do not mix
    check_feature_source(source)


def test_pixel_rows_match_qwens_own_image_processor():
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    images = torch.rand(2, 3, 28, 56, generator=torch.Generator().manual_seed(0))  # already at a multiple of 28
    processor = Qwen2VLImageProcessorPil(do_resize=False, do_rescale=False, do_normalize=False)
    theirs = processor(images=[im.permute(1, 2, 0).numpy() for im in images], return_tensors="pt")
    ours = patchify(images, patch=14, merge=2, temporal=2)
    torch.testing.assert_close(ours, theirs["pixel_values"].float())
    assert theirs["image_grid_thw"].tolist() == [[1, 2, 4]] * 2


def test_image_size_must_fit_the_merge_window():
    with pytest.raises(ValueError, match="multiples of patch_size x spatial_merge_size = 16"):
        Qwen25VLHiddenStates("tiny-qwen2.5-vl", image_size=(30, 64))


def test_pretrained_qwen_folder_loads_offline_and_is_recognized(tmp_path):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, Qwen2_5_VLForConditionalGeneration

    torch.manual_seed(0)
    model = Qwen2_5_VLForConditionalGeneration(build_qwen_config(QWEN_PRESETS["tiny-qwen2.5-vl"]))
    model.save_pretrained(tmp_path / "qwen")
    vocab = {"<pad>": 0, "<unk>": 1, "user": 2, "assistant": 3, "drive": 4, "safely": 5}
    tokenizer = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tokenizer.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    fast = PreTrainedTokenizerFast(tokenizer_object=tokenizer, pad_token="<pad>", unk_token="<unk>")
    fast.add_special_tokens({"additional_special_tokens": ["<|im_start|>", "<|im_end|>"]})
    fast.save_pretrained(tmp_path / "qwen")

    source = build_vlm_features(pretrained=str(tmp_path / "qwen"), prompt="drive safely", image_size=(32, 64), layers=[2])
    assert isinstance(source, Qwen25VLHiddenStates)
    ids = source.input_ids(frames=2)
    assert ids[:2] == fast("<|im_start|>user", add_special_tokens=False).input_ids and ids.count(151) == 2 * 8
    frames = history(frames=2)
    features = source(frames)
    source.model = model.model.eval()  # the in-memory weights give the same hidden states
    torch.testing.assert_close(source(frames)[0], features[0])


def test_unknown_vlm_folders_and_presets_are_named(tmp_path):
    (tmp_path / "config.json").write_text('{"model_type": "idefics3"}')
    with pytest.raises(ValueError, match="idefics3"):
        build_vlm_features(pretrained=str(tmp_path))
    with pytest.raises(ValueError, match="tiny-qwen2.5-vl"):
        build_vlm_features("qwen-huge")
